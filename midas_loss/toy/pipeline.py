"""The CPU mini-reproduction of MIDAS: the whole pipeline at toy scale, on bundled data.

Stages (``python examples/mini_pipeline.py`` or ``midas-loss demo``):

1. **data**: render ``train_pairs`` procedural stereo pairs (:mod:`midas_loss.toy.scenes`) and
   write them to disk as PNG + PFM with a file list (:func:`~midas_loss.toy.write_toy_dataset`).
2. **ensemble**: pre-train the members (``member_archs`` x ``member_seeds``
   :class:`~midas_loss.toy.TinyStereoNet`) with :class:`~midas_loss.losses.LaplacianCE`.
3. **targets**: run the real command line, ``python -m midas_loss generate`` (under
   ``torch.distributed.run`` with one process per worker when ``workers > 1``), on the written
   data set with the trained members: once with the paper preset (MIDAS) and once with
   ``--min-pts 1``, which for the default ``min_pts = 2`` is exactly MIDAS *without
   biased-knowledge filtering* (with ``min_pts = 2`` a DBSCAN noise point is a point with no
   neighbour within the radius; with ``min_pts = 1`` such a point is a cluster of its own,
   which is what ``drop_noise=False`` keeps; every other cluster is unchanged).
4. **students**: train one student per method and seed, from the same initialisation and data
   order per seed: smooth-L1 on soft-argmin (PSMNet's loss), ``LaplacianCE`` (the uni-modal
   target), ``MixtureLaplacianCE`` on the MIDAS targets (read back through
   :class:`~midas_loss.io.StereoTargetDataset`), and the same on the unfiltered targets.
5. **evaluation**: every member and student on the real Middlebury 2014 Motorcycle pair that
   scikit-image ships (:func:`~midas_loss.toy.load_motorcycle`), at half resolution with D = 48
   and at full resolution with D = ``full_bins`` (the weights do not depend on D), with
   soft-argmin and with DME; EPE and > 1/2/3 px rates over the pixels with ground truth. Two
   constant predictors are reported for scale: the median training disparity (the same value
   in pixels at both resolutions) and, marked as an oracle, the median of the test image's own
   ground truth.

Networks train side by side in ``workers`` processes with one thread each (on two cores this
gives more throughput than one process with two threads). Nothing is tuned on the test image:
all settings are fixed before it is loaded, and every number that comes out is reported.

Outputs under ``out``: ``data/`` (the training set), ``cache_midas/`` and
``cache_no_filter/`` (targets), ``checkpoints/``, ``results.json`` (configuration, timings,
every number per seed), ``table.md`` (the printed tables) and ``figures/*.png`` (disparity and
error maps, needs matplotlib).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import multiprocessing as mp
import os
import platform
import queue as queue_mod
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.checks import check_choice, check_number

__all__ = [
    "METHODS",
    "PRESETS",
    "DemoConfig",
    "Method",
    "estimate_seconds",
    "format_tables",
    "load_members",
    "run_pipeline",
]

Method = Literal["smooth_l1", "laplacian_ce", "midas", "midas_no_filter"]

#: The student training methods and their table labels.
METHODS: dict[str, str] = {
    "smooth_l1": "smooth-L1 on soft-argmin",
    "laplacian_ce": "LaplacianCE (uni-modal)",
    "midas": "MIDAS",
    "midas_no_filter": "MIDAS w/o filtering",
}

_PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])
_THRESHOLDS = (1.0, 2.0, 3.0)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the mini-pipeline (see the module docstring for the stages).

    Attributes:
        out: Output folder.
        train_pairs: Number of synthetic training pairs.
        height: Rows of a training pair.
        width: Columns of a training pair.
        num_bins: Disparity bins D of training and of the half-resolution evaluation.
        disp_range: Disparity range of the synthetic scenes (keep ``high < num_bins``).
        member_archs: Architectures of the ensemble (``"gwc"``, ``"concat"``).
        member_seeds: Seeds per member architecture.
        member_steps: Training steps of each member.
        net_width: Feature width of every network (32: ~150k parameters).
        student_arch: Architecture of the students.
        methods: Student methods (keys of :data:`METHODS`).
        seeds: Student seeds (one student per method and seed).
        steps: Training steps of each student.
        batch_size: Training batch size.
        lr: Peak learning rate (Adam, linear warm-up over 5 % of the steps, cosine decay).
        workers: Processes that train side by side (one thread each); 1 = in this process.
        threads: Torch threads per worker.
        full_resolution: Also evaluate at full resolution.
        full_bins: D of the full-resolution evaluation (Motorcycle reaches ~60 px).
        figures: Write PNG figures (needs matplotlib).
        progress: Show progress bars (tqdm) or periodic lines.
    """

    out: str = "midas_demo"
    train_pairs: int = 600
    height: int = 64
    width: int = 128
    num_bins: int = 48
    disp_range: tuple[float, float] = (2.0, 44.0)
    member_archs: tuple[str, ...] = ("gwc", "concat")
    member_seeds: tuple[int, ...] = (0, 1)
    member_steps: int = 400
    net_width: int = 32
    student_arch: str = "gwc"
    methods: tuple[str, ...] = tuple(METHODS)
    seeds: tuple[int, ...] = (0, 1)
    steps: int = 400
    batch_size: int = 8
    lr: float = 1e-3
    workers: int = 2
    threads: int = 1
    full_resolution: bool = True
    full_bins: int = 64
    figures: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        for name in (
            "train_pairs",
            "height",
            "width",
            "num_bins",
            "member_steps",
            "net_width",
            "steps",
            "batch_size",
            "workers",
            "threads",
            "full_bins",
        ):
            check_number(name, getattr(self, name), minimum=1, integer=True)
        check_number("lr", self.lr, minimum=0.0, strict_min=True)
        if self.height < 16 or self.width < 16:
            raise ValueError(
                f"height, width: expected at least 16 each, got {self.height}x{self.width}"
            )
        lo, hi = self.disp_range
        if not 0 <= lo < hi < self.num_bins:
            raise ValueError(
                f"disp_range: expected 0 <= low < high < num_bins={self.num_bins}, got {self.disp_range}"
            )
        if not self.member_archs or not self.member_seeds:
            raise ValueError("member_archs, member_seeds: expected at least one each")
        for i, a in enumerate(self.member_archs):
            check_choice(f"member_archs[{i}]", a, ("gwc", "concat"))
        check_choice("student_arch", self.student_arch, ("gwc", "concat"))
        if not self.methods or not self.seeds:
            raise ValueError("methods, seeds: expected at least one each")
        for i, m in enumerate(self.methods):
            check_choice(f"methods[{i}]", m, tuple(METHODS))
        for name in ("member_seeds", "seeds"):
            vals = getattr(self, name)
            if len(set(vals)) != len(vals) or any(int(s) != s or s < 0 for s in vals):
                raise ValueError(f"{name}: expected distinct non-negative integers, got {vals}")
        if self.net_width % 8:
            raise ValueError(
                f"net_width: expected a multiple of 8 (8 correlation groups), got {self.net_width}"
            )


#: Named configurations: ``default`` (<= 30 min on 2 cores), ``quick`` (<= 2 min), ``smoke``
#: (seconds; the CI test).
PRESETS: dict[str, DemoConfig] = {
    "default": DemoConfig(),
    "quick": DemoConfig(
        train_pairs=48,
        member_seeds=(0,),
        member_steps=30,
        net_width=16,
        steps=30,
        batch_size=4,
        lr=2e-3,
        full_resolution=False,
    ),
    "smoke": DemoConfig(
        train_pairs=4,
        height=32,
        width=64,
        disp_range=(2.0, 20.0),
        member_seeds=(0,),
        member_steps=2,
        net_width=8,
        steps=2,
        batch_size=2,
        workers=1,
        full_resolution=False,
    ),
}


# ------------------------------------------------------------------------------------------
# Networks and checkpoints
# ------------------------------------------------------------------------------------------
def _net(arch: str, width: int, num_bins: int, seed: int | None = None) -> torch.nn.Module:
    from .net import TinyStereoNet

    return TinyStereoNet(num_bins, width, 8, arch=arch, seed=seed)  # type: ignore[arg-type]


def _load_net(path: str, num_bins: int | None = None) -> torch.nn.Module:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    net = _net(ckpt["arch"], int(ckpt["width"]), int(num_bins or ckpt["num_bins"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval()


def load_members(paths: Sequence[str | os.PathLike[str]]) -> list[torch.nn.Module]:
    """The ensemble members saved by the pipeline, in evaluation mode (inputs in [0, 1]).

    Args:
        paths: Checkpoint files (``checkpoints/member_*.pt``).

    Returns:
        One :class:`~midas_loss.toy.TinyStereoNet` per file.
    """
    return [_load_net(os.fspath(p)) for p in paths]


# ------------------------------------------------------------------------------------------
# Worker side (runs in the worker processes, or in this one with workers = 1)
# ------------------------------------------------------------------------------------------
_REPORT: Callable[[str, int], None] | None = None
_DATA_CACHE: dict[str, tuple[Tensor, Tensor, Tensor]] = {}


def _init_worker(q: Any, threads: int) -> None:
    global _REPORT
    torch.set_num_threads(threads)
    _REPORT = lambda name, n: q.put((name, n))  # noqa: E731


def _report(name: str, n: int) -> None:
    if _REPORT is not None:
        _REPORT(name, n)


def _write_shard(root: str, seeds: list[int], cfg: dict[str, Any], part: str) -> int:
    from .scenes import SceneConfig, write_toy_dataset

    write_toy_dataset(root, seeds, SceneConfig(**cfg), list_name=part, occlusion=False)
    return len(seeds)


def _images(root: str, filelist: str) -> tuple[Tensor, Tensor, Tensor]:
    """All pairs of the list in memory: uint8 (N, 3, H, W) x2 and float32 (N, H, W)."""
    key = os.path.abspath(filelist)
    if key not in _DATA_CACHE:
        from ..io import read_disparity, read_filelist, read_image

        samples = read_filelist(filelist, root, require_disparity=True)
        lefts, rights, disps = [], [], []
        for s in samples:
            lefts.append(torch.from_numpy(read_image(s.resolve("left"))).permute(2, 0, 1))
            rights.append(torch.from_numpy(read_image(s.resolve("right"))).permute(2, 0, 1))
            disps.append(
                torch.from_numpy(np.asarray(read_disparity(s.resolve("disparity")), np.float32))
            )
        _DATA_CACHE.clear()
        _DATA_CACHE[key] = (torch.stack(lefts), torch.stack(rights), torch.stack(disps))
    return _DATA_CACHE[key]


def _lr_factor(step: int, total: int) -> float:
    warm = max(1, total // 20)
    if step < warm:
        return (step + 1) / warm
    t = (step - warm) / max(1, total - warm)
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))


def _train(job: dict[str, Any]) -> torch.nn.Module:
    from ..estimators import soft_argmin
    from ..io import StereoTargetDataset
    from ..losses import LaplacianCE, MixtureLaplacianCE

    d = int(job["num_bins"])
    net = _net(job["arch"], job["width"], d, seed=job["init_seed"]).train()
    opt = torch.optim.Adam(net.parameters(), lr=job["lr"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, job["steps"]))
    method = job["method"]
    lefts, rights, disps = _images(job["root"], job["filelist"])
    targets: StereoTargetDataset | None = None
    if method in ("midas", "midas_no_filter"):
        targets = StereoTargetDataset(
            job["filelist"],
            job["root"],
            job["cache"],
            None,
            normalize="unit",
            num_slots=job["num_slots"],
        )
        if len(targets) != len(disps):
            raise ValueError(f"{job['cache']}: expected {len(disps)} samples, got {len(targets)}")
        mixture_ce = MixtureLaplacianCE(d, from_logits=True)
    laplace_ce = LaplacianCE(d, from_logits=True)
    gen = torch.Generator().manual_seed(int(job["data_seed"]))
    n = len(disps)
    order = torch.randperm(n, generator=gen)
    pos = 0
    report_every = max(1, job["steps"] // 50)
    reported = 0
    for step in range(job["steps"]):
        if pos + job["batch_size"] > n:
            order, pos = torch.randperm(n, generator=gen), 0
        idx = order[pos : pos + job["batch_size"]]
        pos += job["batch_size"]
        left = lefts[idx].float().div_(255.0)
        right = rights[idx].float().div_(255.0)
        disp = disps[idx]
        prob, logits = net(left, right, return_logits=True)
        if method == "smooth_l1":
            valid = torch.isfinite(disp) & (disp > 0) & (disp < d)
            safe = torch.where(valid, disp, torch.zeros_like(disp))
            per_pixel = F.smooth_l1_loss(
                soft_argmin(prob, check_values=False), safe, reduction="none"
            )
            loss = (per_pixel * valid).sum() / valid.sum().clamp_min(1)
        elif method == "laplacian_ce":
            loss = laplace_ce(logits, disp)
        else:
            if targets is None:  # pragma: no cover - set above for these methods
                raise RuntimeError(f"method {method!r}: no target dataset")
            target = torch.stack([targets[int(i)][3] for i in idx])
            loss = mixture_ce(logits, target, disp)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % report_every == 0 or step + 1 == job["steps"]:
            _report(job["name"], step + 1 - reported)
            reported = step + 1
    torch.save(
        {
            "arch": job["arch"],
            "width": job["width"],
            "num_bins": d,
            "state_dict": net.state_dict(),
            "method": method,
            "steps": job["steps"],
        },
        job["checkpoint"],
    )
    return net.eval()


def _scores(pred: Tensor, gt: Tensor, num_bins: int) -> dict[str, float]:
    from ..metrics import bad_pixel_rate, epe

    out = {"epe": float(epe(pred[None], gt[None], max_disp=num_bins))}
    for t in _THRESHOLDS:
        out[f"bad_{t:g}"] = float(bad_pixel_rate(pred[None], gt[None], t, max_disp=num_bins))
    return out


@torch.no_grad()
def _evaluate(
    checkpoint: str, resolutions: dict[str, int]
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    from ..estimators import dme, soft_argmin
    from .motorcycle import load_motorcycle

    scores: dict[str, Any] = {}
    maps: dict[str, np.ndarray] = {}
    for res, bins in resolutions.items():
        pair = load_motorcycle(res)  # type: ignore[arg-type]
        net = _load_net(checkpoint, bins)
        prob = net(pair.left[None], pair.right[None])
        preds = {"soft_argmin": soft_argmin(prob)[0], "dme": dme(prob)[0]}
        scores[res] = {k: _scores(v, pair.disparity, bins) for k, v in preds.items()}
        for k, v in preds.items():
            maps[f"{res}/{k}"] = v.numpy().astype(np.float16)
    return scores, maps


def _run_job(job: dict[str, Any]) -> dict[str, Any]:
    t0 = time.perf_counter()
    _train(job)
    t1 = time.perf_counter()
    scores, maps = _evaluate(job["checkpoint"], job["resolutions"])
    return {
        "name": job["name"],
        "scores": scores,
        "maps": maps,
        "train_seconds": t1 - t0,
        "eval_seconds": time.perf_counter() - t1,
    }


# ------------------------------------------------------------------------------------------
# Driver side
# ------------------------------------------------------------------------------------------
class _Progress:
    """One progress bar per stage (tqdm when installed, else a line every 15 s)."""

    def __init__(self, total: int, desc: str, unit: str, enabled: bool) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, 0
        self.enabled, self.bar, self.t0, self.last = enabled, None, time.perf_counter(), 0.0
        if enabled:
            try:
                from tqdm.auto import tqdm

                self.bar = tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True)
            except ImportError:
                pass

    def update(self, n: int) -> None:
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
        elif self.enabled and time.perf_counter() - self.last > 15:
            self.last = time.perf_counter()
            print(f"{self.desc}: {self.n}/{self.total} {self.unit}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Runner:
    """Runs jobs in a pool of spawned one-thread processes (or here, for workers = 1)."""

    def __init__(self, workers: int, threads: int) -> None:
        self.workers = workers
        self.pool: cf.ProcessPoolExecutor | None = None
        self.queue: Any = None
        if workers > 1:
            ctx = mp.get_context("spawn")
            self.queue = ctx.Queue()
            self.pool = cf.ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_init_worker, initargs=(self.queue, threads)
            )
        else:
            self.queue = queue_mod.Queue()
            self._old_threads = torch.get_num_threads()
            _init_worker(self.queue, threads)

    def map(
        self,
        fn: Callable[..., Any],
        args: list[tuple[Any, ...]],
        bar: _Progress,
        count: Callable[[Any], int] | None = None,
    ) -> list[Any]:
        """``[fn(*a) for a in args]``; messages on the queue and ``count(result)`` feed the bar."""
        results: list[Any] = [None] * len(args)
        if self.pool is None:
            for i, a in enumerate(args):
                results[i] = fn(*a)
                self._drain(bar)
                if count is not None:
                    bar.update(count(results[i]))
            return results
        futures = {self.pool.submit(fn, *a): i for i, a in enumerate(args)}
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            self._drain(bar)
            for f in done:
                results[futures[f]] = f.result()
                if count is not None:
                    bar.update(count(results[futures[f]]))
        self._drain(bar)
        return results

    def _drain(self, bar: _Progress) -> None:
        while True:
            try:
                _name, n = self.queue.get_nowait()
            except queue_mod.Empty:
                return
            bar.update(n)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
        else:
            global _REPORT
            _REPORT = None
            torch.set_num_threads(self._old_threads)


def _calibrate(cfg: DemoConfig) -> dict[str, float]:
    """Seconds per training step (per architecture, one thread) and per generated image."""
    old = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        g = torch.Generator().manual_seed(0)
        b, h, w = cfg.batch_size, cfg.height, cfg.width
        left, right = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)
        disp = cfg.disp_range[0] + (cfg.disp_range[1] - cfg.disp_range[0]) * torch.rand(
            b, h, w, generator=g
        )
        out: dict[str, float] = {}
        from ..losses import laplacian_ce

        for arch in sorted(set(cfg.member_archs) | {cfg.student_arch}):
            net = _net(arch, cfg.net_width, cfg.num_bins, seed=0)
            opt = torch.optim.Adam(net.parameters())
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                _p, logits = net(left, right, return_logits=True)
                laplacian_ce(logits, disp, from_logits=True).backward()
                opt.step()
                opt.zero_grad()
                times.append(time.perf_counter() - t0)
            out[f"step_{arch}"] = min(times[1:])
            net.eval()
            with torch.no_grad():
                t0 = time.perf_counter()
                net(left[:1], right[:1])
                out[f"forward_{arch}"] = time.perf_counter() - t0
        return out
    finally:
        torch.set_num_threads(old)


def _schedule(times: list[float], workers: int) -> float:
    """Wall time of greedy list scheduling of the job times on ``workers`` slots."""
    slots = [0.0] * max(1, min(workers, len(times) or 1))
    for t in sorted(times, reverse=True):
        slots[slots.index(min(slots))] += t
    return max(slots)


def estimate_seconds(cfg: DemoConfig, calib: dict[str, float]) -> dict[str, float]:
    """Estimated wall seconds per stage from :func:`_calibrate`'s measurements.

    The constants (scene rendering ~0.05 s per 64x128 pair, target building ~0.1 s per image,
    evaluation ~60x a 64x128 forward at half resolution and ~4x more at full, 10 % loss
    of throughput per extra busy core) were measured on a shared 2-core machine.
    """
    par = 1.0 if cfg.workers == 1 else 1.0 / 0.9
    px = cfg.height * cfg.width / (64 * 128)
    data = (
        _schedule([0.05 * px * cfg.train_pairs / max(1, cfg.workers)] * cfg.workers, cfg.workers)
        * par
    )
    eval_one = 60 * calib[f"forward_{cfg.student_arch}"] / px * (5 if cfg.full_resolution else 1)
    members = [
        cfg.member_steps * calib[f"step_{a}"] + eval_one
        for a in cfg.member_archs
        for _ in cfg.member_seeds
    ]
    fwd = sum(calib[f"forward_{a}"] for a in cfg.member_archs) * len(cfg.member_seeds)
    n_gen = sum(m in ("midas", "midas_no_filter") for m in cfg.methods)
    gen = n_gen * (cfg.train_pairs * (fwd + 0.1 * px) / cfg.workers * par + 8.0)
    students = [
        cfg.steps * calib[f"step_{cfg.student_arch}"] * 1.05 + eval_one
        for _ in cfg.methods
        for _ in cfg.seeds
    ]
    est = {
        "startup": 5.0 if cfg.workers > 1 else 0.0,
        "data": data,
        "ensemble": _schedule(members, cfg.workers) * par,
        "targets": gen,
        "students": _schedule(students, cfg.workers) * par,
    }
    est["total"] = sum(est.values())
    return est


def _generate(
    cfg: DemoConfig,
    out: Path,
    filelist: Path,
    cache: Path,
    spec: str,
    extra: list[str],
    log: Callable[[str], None],
) -> float:
    """Targets with the real command line; returns the seconds it took."""
    cmd = [sys.executable]
    if cfg.workers > 1:
        cmd += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(cfg.workers)]
    cmd += [
        "-m",
        "midas_loss",
        "generate",
        "--list",
        str(filelist),
        "--root",
        str(filelist.parent),
        "--out",
        str(cache),
        "--ensemble",
        spec,
        "--normalize",
        "unit",
        "--workers",
        "0",
        "--device",
        "cpu",
        "--overwrite",
        *extra,
    ]
    if not cfg.progress:
        cmd.append("--no-progress")
    env = dict(os.environ)
    env["PYTHONPATH"] = _PACKAGE_PARENT + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = str(cfg.threads)
    env["CUDA_VISIBLE_DEVICES"] = ""
    log("$ " + " ".join(c if " " not in c else repr(c) for c in cmd[1:]))
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd, env=env, cwd=str(out), stdout=subprocess.PIPE, stderr=None, text=True
    )
    if proc.stdout:
        log(proc.stdout.rstrip())
    if proc.returncode != 0:
        raise RuntimeError(
            f"midas-loss generate failed with exit status {proc.returncode}: {' '.join(cmd)}"
        )
    return time.perf_counter() - t0


def _num_slots(cache: Path) -> int:
    from ..io import read_target_shape

    shapes = [read_target_shape(p)[0] for p in sorted(cache.rglob("*.npz"))]
    if not shapes:
        raise RuntimeError(f"{cache}: no target files were generated")
    return max(shapes)


def _constant_rows(train_disp: Tensor, resolutions: dict[str, int]) -> dict[str, Any]:
    from .motorcycle import load_motorcycle

    rows: dict[str, Any] = {"constant (train median)": {}, "constant (test median, oracle)": {}}
    train_median = float(train_disp[torch.isfinite(train_disp)].median())
    for res, bins in resolutions.items():
        gt = load_motorcycle(res).disparity  # type: ignore[arg-type]
        ok = torch.isfinite(gt) & (gt > 0) & (gt < bins)
        for name, value in (
            ("constant (train median)", train_median),
            ("constant (test median, oracle)", float(gt[ok].median())),
        ):
            s = _scores(torch.full_like(gt, value), gt, bins)
            rows[name][res] = {"soft_argmin": s, "dme": s, "value": value}
    return rows


def _agg(values: list[float]) -> tuple[float, float]:
    """Mean and half-range ((max - min) / 2) over seeds."""
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float((a.max() - a.min()) / 2) if len(a) > 1 else 0.0


def format_tables(results: dict[str, Any]) -> str:
    """Markdown tables of a :func:`run_pipeline` result, one per evaluation resolution.

    Args:
        results: The result (or the ``results.json`` it wrote).

    Returns:
        The tables; cells are ``mean ± half-range over seeds`` (EPE in px, rates in %).
    """
    lines: list[str] = []
    keys = ["epe"] + [f"bad_{t:g}" for t in _THRESHOLDS]
    heads = ["EPE", ">1px", ">2px", ">3px"]
    groups: list[tuple[str, list[dict[str, Any]]]] = []
    by_method: dict[str, list[dict[str, Any]]] = {}
    for s in results["students"]:
        by_method.setdefault(s["method"], []).append(s)
    for m, runs in by_method.items():
        groups.append((f"{METHODS[m]} (n={len(runs)})", runs))
    for mem in results["members"]:
        groups.append((f"member {mem['name']} (LaplacianCE)", [mem]))
    for name, row in results["constants"].items():
        groups.append((name, [{"scores": row}]))
    for res, bins in results["resolutions"].items():
        pair_shape = results["evaluation_sizes"][res]
        lines.append(f"Motorcycle, {res} resolution ({pair_shape[0]}x{pair_shape[1]}, D = {bins}):")
        lines.append("")
        lines.append(
            "| method | "
            + " | ".join(f"{e} {h}" for e in ("soft-argmin", "DME") for h in heads)
            + " |"
        )
        lines.append("|---|" + "---:|" * 8)
        for label, runs in groups:
            cells = []
            for est in ("soft_argmin", "dme"):
                for k in keys:
                    mean, spread = _agg([r["scores"][res][est][k] for r in runs])
                    cells.append(f"{mean:.2f}" + (f" ± {spread:.2f}" if len(runs) > 1 else ""))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _figures(
    results: dict[str, Any],
    maps: dict[str, dict[str, np.ndarray]],
    out: Path,
    log: Callable[[str], None],
) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib is not installed: no figures (pip install 'midas-loss[plot]')")
        return []
    from .motorcycle import load_motorcycle

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    first_seed = results["config"]["seeds"][0]
    rows = [(f"member {m['name']}", m["name"]) for m in results["members"]]
    rows += [
        (f"{METHODS[s['method']]} (seed {s['seed']})", s["name"])
        for s in results["students"]
        if s["seed"] == first_seed
    ]
    disp_cmap = plt.get_cmap("turbo").copy()
    disp_cmap.set_bad("0.6")
    err_cmap = plt.get_cmap("magma").copy()
    err_cmap.set_bad("0.6")
    for res in results["resolutions"]:
        pair = load_motorcycle(res)  # type: ignore[arg-type]
        gt = pair.disparity.numpy()
        ok = np.isfinite(gt)
        vmax = float(np.nanmax(np.where(ok, gt, np.nan)))
        for est in ("dme", "soft_argmin"):
            n = len(rows) + 1
            aspect = gt.shape[1] / gt.shape[0]
            fig, axes = plt.subplots(
                n,
                2,
                figsize=(2 * 2.4 * aspect + 1.0, 2.4 * n + 0.4),
                squeeze=False,
                layout="constrained",
            )
            axes[0, 0].imshow(pair.left.permute(1, 2, 0).numpy())
            axes[0, 0].set_title("left image", fontsize=9)
            axes[0, 1].imshow(np.where(ok, gt, np.nan), cmap=disp_cmap, vmin=0, vmax=vmax)
            axes[0, 1].set_title("ground truth (grey: none)", fontsize=9)
            for r, (label, name) in enumerate(rows, start=1):
                pred = maps[name][f"{res}/{est}"].astype(np.float32)
                err = np.where(ok, np.abs(pred - np.where(ok, gt, 0)), np.nan)
                score = results["scores_by_name"][name][res][est]
                axes[r, 0].imshow(pred, cmap="turbo", vmin=0, vmax=vmax)
                axes[r, 0].set_title(f"{label}", fontsize=8)
                im = axes[r, 1].imshow(err, cmap=err_cmap, vmin=0, vmax=5)
                axes[r, 1].set_title(
                    f"|error| (0-5 px, grey: no ground truth): EPE {score['epe']:.2f}, "
                    f">2px {score['bad_2']:.1f} %",
                    fontsize=8,
                )
            for ax in axes.flat:
                ax.set_xticks([])
                ax.set_yticks([])
            fig.colorbar(im, ax=axes[1:, 1].tolist(), shrink=0.4, label="|error| px", aspect=30)
            fig.suptitle(
                f"Motorcycle, {res} resolution, {'DME' if est == 'dme' else 'soft-argmin'}",
                fontsize=10,
            )
            path = fig_dir / f"motorcycle_{res}_{est}.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            written.append(str(path))
    return written


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run_pipeline(
    config: DemoConfig | None = None,
    *,
    log: Callable[[str], None] | None = None,
    dry_run: bool = False,
) -> dict[str, Any]:
    """Run the whole mini-pipeline (see the module docstring) and write its outputs.

    Args:
        config: The settings (default :data:`PRESETS` ``["default"]``).
        log: Where messages go (default ``print``).
        dry_run: Only calibrate and print the plan and time estimate.

    Returns:
        Everything ``results.json`` holds: configuration, estimate, stage timings, per-run
        scores, the tables (``"tables"``) and the figure paths.
    """
    cfg = PRESETS["default"] if config is None else config
    if not isinstance(cfg, DemoConfig):
        raise TypeError(f"config: expected a DemoConfig, got {type(cfg).__name__}")
    say = log or (lambda m: print(m, flush=True))
    out = Path(cfg.out).resolve()
    resolutions = {"half": cfg.num_bins}
    if cfg.full_resolution:
        resolutions["full"] = cfg.full_bins
    n_members = len(cfg.member_archs) * len(cfg.member_seeds)
    n_students = len(cfg.methods) * len(cfg.seeds)

    calib = _calibrate(cfg)
    est = estimate_seconds(cfg, calib)
    say(f"midas-loss mini-pipeline -> {out}")
    say(
        f"  {cfg.train_pairs} toy pairs {cfg.height}x{cfg.width}, D = {cfg.num_bins}; "
        f"ensemble {n_members} x TinyStereoNet(width {cfg.net_width}) "
        f"{'/'.join(cfg.member_archs)} x seeds {list(cfg.member_seeds)}, {cfg.member_steps} steps; "
        f"students {cfg.student_arch}: {len(cfg.methods)} methods x seeds {list(cfg.seeds)}, "
        f"{cfg.steps} steps, batch {cfg.batch_size}; {cfg.workers} worker process(es) x "
        f"{cfg.threads} thread(s)"
    )
    say("  measured here: " + ", ".join(f"{k} {v:.3f} s" for k, v in calib.items()))
    say(
        f"  estimated time: ~{est['total'] / 60:.1f} min ("
        + ", ".join(f"{k} {v / 60:.1f}" for k, v in est.items() if k != "total")
        + " min)"
    )
    if dry_run:
        return {"config": asdict(cfg), "calibration": calib, "estimate": est}

    out.mkdir(parents=True, exist_ok=True)
    for sub in ("checkpoints", "figures"):
        (out / sub).mkdir(exist_ok=True)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    runner = _Runner(cfg.workers, cfg.threads)
    try:
        # 1. data
        t0 = time.perf_counter()
        data = out / "data"
        if data.exists():
            shutil.rmtree(data)
        data.mkdir(parents=True)
        scene = {"height": cfg.height, "width": cfg.width, "disp_range": tuple(cfg.disp_range)}
        chunk = max(1, min(32, math.ceil(cfg.train_pairs / cfg.workers)))
        shards = [
            list(range(i, min(i + chunk, cfg.train_pairs)))
            for i in range(0, cfg.train_pairs, chunk)
        ]
        say(f"1/4 data: rendering {cfg.train_pairs} pairs to {data}")
        bar = _Progress(cfg.train_pairs, "1/4 data", "pair", cfg.progress)
        runner.map(
            _write_shard,
            [(str(data), s, scene, f"part{i:04d}.txt") for i, s in enumerate(shards)],
            bar,
            count=lambda n: n,
        )
        bar.close()
        filelist = data / "train.txt"
        with open(filelist, "w") as f:
            for i in range(len(shards)):
                part = data / f"part{i:04d}.txt"
                f.write(part.read_text())
                part.unlink()
        timings["data"] = time.perf_counter() - t0

        base = {
            "root": str(data),
            "filelist": str(filelist),
            "num_bins": cfg.num_bins,
            "width": cfg.net_width,
            "lr": cfg.lr,
            "batch_size": cfg.batch_size,
            "resolutions": resolutions,
            "cache": None,
            "num_slots": None,
        }

        # 2. ensemble
        t0 = time.perf_counter()
        member_jobs = []
        for arch in cfg.member_archs:
            for seed in cfg.member_seeds:
                name = f"{arch}-s{seed}"
                member_jobs.append(
                    dict(
                        base,
                        name=name,
                        arch=arch,
                        method="laplacian_ce",
                        init_seed=1000 + seed,
                        data_seed=1000 + seed,
                        steps=cfg.member_steps,
                        checkpoint=str(out / "checkpoints" / f"member_{name}.pt"),
                    )
                )
        say(f"2/4 ensemble: {n_members} members x {cfg.member_steps} steps (LaplacianCE)")
        bar = _Progress(
            n_members * cfg.member_steps, "2/4 ensemble (LaplacianCE)", "step", cfg.progress
        )
        member_res = runner.map(_run_job, [(j,) for j in member_jobs], bar)
        bar.close()
        timings["ensemble"] = time.perf_counter() - t0

        # 3. targets, with the real command line
        t0 = time.perf_counter()
        ens_py = out / "ensemble.py"
        ens_py.write_text(
            '"""The toy ensemble of the mini-pipeline (written by midas_loss.toy.pipeline)."""\n\n'
            "from midas_loss.toy.pipeline import load_members\n\n"
            f"CHECKPOINTS = {[j['checkpoint'] for j in member_jobs]!r}\n\n\n"
            "def members():\n    return load_members(CHECKPOINTS)\n"
        )
        caches = {
            "midas": (out / "cache_midas", []),
            "midas_no_filter": (out / "cache_no_filter", ["--min-pts", "1"]),
        }
        num_slots: dict[str, int] = {}
        for m, (cache, extra) in caches.items():
            if m not in cfg.methods:
                continue
            say(f"3/4 targets ({METHODS[m]}):")
            _generate(cfg, out, filelist, cache, f"{ens_py}:members", extra, say)
            num_slots[m] = _num_slots(cache)
        timings["targets"] = time.perf_counter() - t0

        # 4. students
        t0 = time.perf_counter()
        student_jobs = []
        for seed in cfg.seeds:
            for m in cfg.methods:
                name = f"{m}-s{seed}"
                job = dict(
                    base,
                    name=name,
                    arch=cfg.student_arch,
                    method=m,
                    init_seed=seed,
                    data_seed=seed,
                    steps=cfg.steps,
                    checkpoint=str(out / "checkpoints" / f"student_{name}.pt"),
                )
                if m in caches:
                    job.update(cache=str(caches[m][0]), num_slots=num_slots[m])
                student_jobs.append(job)
        say(f"4/4 students: {n_students} x {cfg.steps} steps, then evaluation on Motorcycle")
        bar = _Progress(n_students * cfg.steps, "4/4 students", "step", cfg.progress)
        student_res = runner.map(_run_job, [(j,) for j in student_jobs], bar)
        bar.close()
        timings["students"] = time.perf_counter() - t0
    finally:
        runner.close()

    _l, _r, train_disp = _images(str(data), str(filelist))
    from .motorcycle import load_motorcycle

    sizes = {res: list(load_motorcycle(res).disparity.shape) for res in resolutions}  # type: ignore[arg-type]
    results: dict[str, Any] = {
        "config": asdict(cfg),
        "environment": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
        },
        "calibration": calib,
        "estimate_seconds": est,
        "resolutions": resolutions,
        "evaluation_sizes": sizes,
        "num_slots": num_slots,
        "members": [
            {
                "name": j["name"],
                "arch": j["arch"],
                "seed": j["init_seed"] - 1000,
                "scores": r["scores"],
                "train_seconds": r["train_seconds"],
            }
            for j, r in zip(member_jobs, member_res, strict=True)
        ],
        "students": [
            {
                "name": j["name"],
                "method": j["method"],
                "seed": j["init_seed"],
                "scores": r["scores"],
                "train_seconds": r["train_seconds"],
            }
            for j, r in zip(student_jobs, student_res, strict=True)
        ],
        "constants": _constant_rows(train_disp, resolutions),
    }
    results["scores_by_name"] = {r["name"]: r["scores"] for r in member_res + student_res}
    maps = {r["name"]: r["maps"] for r in member_res + student_res}
    t0 = time.perf_counter()
    results["figures"] = _figures(results, maps, out, say) if cfg.figures else []
    timings["report"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    results["seconds"] = timings
    results["tables"] = format_tables(results)
    (out / "results.json").write_text(json.dumps(_jsonable(results), indent=1))
    (out / "table.md").write_text(results["tables"] + "\n")
    say("")
    say(results["tables"])
    say("cells: mean ± half-range over seeds (EPE in px, >N px in % of pixels with ground truth)")
    say(
        "time: "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items())
        + f" (estimate {est['total'] / 60:.1f} min)"
    )
    say(
        f"wrote {out / 'results.json'}, {out / 'table.md'}"
        + (
            f", {len(results['figures'])} figures in {out / 'figures'}"
            if results["figures"]
            else ""
        )
    )
    return results


