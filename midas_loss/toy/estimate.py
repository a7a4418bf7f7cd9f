"""The mini-pipeline's time estimate (internal API of the toy pipeline).

:func:`calibrate` measures this machine the way the run will use it: with several workers it
runs :func:`calibrate_worker` in every worker process at once (started together), so that two
processes sharing the cores (two SMT threads of one core, memory bandwidth, other jobs) are
measured as they will run, not one process alone on an idle machine. Each worker times a few
training steps per architecture, forward passes, one evaluation on the Motorcycle pair, the
rendering and writing of a toy pair, and the MIDAS target of one image from synthetic member
volumes with the tails of trained members (:func:`synthetic_volumes`) and its cache file. :func:`estimate_seconds` turns these
into seconds per stage (greedy :func:`schedule` of the jobs on the workers).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..distillation import DISTILLATION_METHODS as DISTILLATION
from .config import TARGETS, DemoConfig, spec_members
from .training import build_net

__all__ = [
    "calibrate",
    "calibrate_worker",
    "describe",
    "estimate_seconds",
    "schedule",
    "synthetic_volumes",
]

#: Timed training steps per architecture (after two untimed ones), the architectures in turn.
CALIBRATION_STEPS = 6
#: A process start-up (each ``midas-loss generate`` under ``torch.distributed.run``:
#: interpreters, imports, the numba cache) in units of one toy pair's data stage
#: (``calib["pair"]``: the machine's speed at Python and file work). Measured on the 2-core
#: machine of docs/mini_pipeline.md.
STARTUP_PAIRS = 100.0


def synthetic_volumes(
    members: int, num_bins: int, height: int, width: int, seed: int = 0
) -> tuple[list[Tensor], Tensor]:
    """Member probability volumes shaped like those of trained toy members, and their label.

    Each member puts ~0.9 of the mass in a Laplace peak (b = 1 bin) near the label (its own
    offset, up to ±1 bin), a second peak in a third of the pixels, and the rest in a noisy
    floor of about 2e-3 per bin: the flat tails that Algorithm 1 breaks into one-bin modes
    (docs/mini_pipeline.md, "max_modes on trained toy members"), which is where the target's
    time goes.

    Args:
        members: Number of volumes M.
        num_bins: D.
        height: Rows H.
        width: Columns W.
        seed: Generator seed.

    Returns:
        M volumes and the label (bins).

    Shape:
        - volumes: M x (1, D, H, W), each summing to 1 over D
        - label: (1, H, W)
    """
    g = torch.Generator().manual_seed(seed)
    label = 2 + (num_bins - 6) * torch.rand(1, height, width, generator=g)
    bins = torch.arange(num_bins, dtype=torch.float32).view(1, -1, 1, 1)
    vols = []
    for _ in range(members):
        mu = label + 2 * torch.rand(label.shape, generator=g) - 1
        other = (num_bins - 1) * torch.rand(label.shape, generator=g)
        second = (torch.rand(label.shape, generator=g) < 1 / 3).float()
        p = 0.9 * torch.exp(-(bins - mu[:, None]).abs())
        p = p + 0.3 * second[:, None] * torch.exp(-(bins - other[:, None]).abs() / 1.5)
        p = p + 2e-3 * (0.5 + torch.rand(1, num_bins, height, width, generator=g))
        vols.append(p / p.sum(1, keepdim=True))
    return vols, label


def _median_time(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _wait_for(rendezvous: str, index: int, count: int, timeout: float = 60.0) -> None:
    """Start together: mark this worker ready, wait (at most ``timeout`` s) for all."""
    folder = Path(rendezvous)
    (folder / f"ready{index}").touch()
    end = time.monotonic() + timeout
    while len(list(folder.glob("ready*"))) < count and time.monotonic() < end:
        time.sleep(0.01)


def calibrate_worker(
    cfg: DemoConfig, index: int = 0, scratch: str | None = None, count: int = 1
) -> dict[str, float]:
    """One worker's measurements (seconds), on ``cfg.threads`` torch threads.

    Args:
        cfg: The settings.
        index: This worker's number.
        scratch: A folder for the files it writes, where the ``count`` workers also meet
            before they start (``None``: a temporary folder, no meeting).
        count: The number of workers that meet there.

    Returns:
        ``step_<arch>`` (a training step, the median of :data:`CALIBRATION_STEPS`),
        ``forward_<arch>`` (a forward pass of one 64x128 pair), ``eval`` (evaluation of one
        network at ``cfg.eval_scale``: forward, soft-argmin, DME), ``pair`` (rendering and
        writing one toy pair), ``target`` (the MIDAS target of one training image from the
        whole ensemble), ``write`` (writing it to a cache file), ``read`` (reading a training
        sample with its target, as a MIDAS student does), ``step_mixture`` (a student's step
        with ``MixtureLaplacianCE``, when a method trains with it), and when
        ``cfg.methods`` train on them ``adl_target`` (a batch) and ``dense_target`` (an image,
        the mean over the dense methods).
    """
    from ..estimators import dme, soft_argmin
    from ..io import (
        load_target,
        read_disparity,
        read_image,
        read_target_shape,
        save_target,
    )
    from ..losses import laplacian_ce
    from ..target import midas_target
    from .geometry import SceneConfig
    from .scenes import write_toy_dataset
    from .training import _motorcycle

    old = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        g = torch.Generator().manual_seed(index)
        b, h, w, d = cfg.batch_size, cfg.height, cfg.width, cfg.num_bins
        left, right = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)
        lo, hi = cfg.disp_range
        disp = lo + (hi - lo) * torch.rand(b, h, w, generator=g)
        pair = _motorcycle(cfg.eval_scale)
        out: dict[str, float] = {}
        if scratch is not None:
            _wait_for(scratch, index, count)
        archs = sorted(set(cfg.member_archs) | {cfg.student_arch})
        nets = {a: build_net(a, cfg.net_width, d, seed=0) for a in archs}
        opts = {a: torch.optim.Adam(nets[a].parameters()) for a in archs}

        def step(arch: str) -> None:
            _p, logits = nets[arch](left, right, return_logits=True)
            laplacian_ce(logits, disp, from_logits=True).backward()
            opts[arch].step()
            opts[arch].zero_grad()

        steps: dict[str, list[float]] = {a: [] for a in archs}
        for i in range(2 + CALIBRATION_STEPS):  # the architectures in turn: the same load
            for a in archs:
                t0 = time.perf_counter()
                step(a)
                if i >= 2:
                    steps[a].append(time.perf_counter() - t0)
        for a in archs:
            out[f"step_{a}"] = statistics.median(steps[a])
            nets[a].eval()
            with torch.no_grad():
                out[f"forward_{a}"] = _median_time(lambda: nets[a](left[:1], right[:1]), 3)  # noqa: B023
        net = build_net(cfg.student_arch, cfg.net_width, d, seed=0).eval()

        def evaluate() -> None:
            prob = net(pair.left[None], pair.right[None])
            soft_argmin(prob)
            dme(prob)

        with torch.no_grad():
            out["eval"] = _median_time(evaluate, 1, warmup=0)
        scene = SceneConfig(height=h, width=w, disp_range=tuple(cfg.disp_range))
        folder = Path(scratch or tempfile.gettempdir()) / f"worker{index}"
        seeds = iter(range(10**6, 10**6 + 3))
        out["pair"] = _median_time(  # render and write one pair, as the data stage does
            lambda: write_toy_dataset(folder, [next(seeds)], scene, occlusion=False), 2
        )
        m = len(cfg.member_archs) * len(cfg.member_seeds)
        vols, label = synthetic_volumes(m, d, h, w, seed=index)
        midas_target([v[..., :2, :4] for v in vols], label[..., :2, :4])  # load the kernels
        t0 = time.perf_counter()
        params = midas_target(vols, label)
        out["target"] = time.perf_counter() - t0
        out["write"] = _median_time(lambda: save_target(folder / "t.npz", params[0], {"m": m}), 2)
        stem = f"{10**6 + 2:06d}"

        def read() -> None:  # a MIDAS student's sample (StereoTargetDataset's reads)
            read_image(folder / "left" / f"{stem}.png")
            read_image(folder / "right" / f"{stem}.png")
            read_disparity(folder / "disp" / f"{stem}.pfm")
            read_target_shape(folder / "t.npz")
            load_target(folder / "t.npz")

        out["read"] = _median_time(read, 3)
        if any(m in TARGETS and TARGETS[m].target in ("midas", "adl") for m in cfg.methods):
            out["step_mixture"] = _mixture_step(cfg, nets[cfg.student_arch], left, right, params, disp)
        out.update(_calibrate_npy_targets(cfg, disp, g))
        return out
    finally:
        torch.set_num_threads(old)


def _mixture_step(
    cfg: DemoConfig, net: torch.nn.Module, left: Tensor, right: Tensor, params: Tensor, disp: Tensor
) -> float:
    """A student's training step with ``MixtureLaplacianCE`` on a batch of MIDAS targets."""
    from ..losses import MixtureLaplacianCE

    loss = MixtureLaplacianCE(cfg.num_bins, from_logits=True)
    target = params.expand(left.shape[0], *params.shape[1:]).contiguous()
    opt = torch.optim.Adam(net.train().parameters())

    def step() -> None:
        _p, logits = net(left, right, return_logits=True)
        loss(logits, target, disp).backward()
        opt.step()
        opt.zero_grad()

    return _median_time(step, CALIBRATION_STEPS // 2, warmup=1)


def _calibrate_npy_targets(
    cfg: DemoConfig, disp: torch.Tensor, g: torch.Generator
) -> dict[str, float]:
    """Seconds of the ``.npy`` targets of the study (ADL's per batch, a dense one per image
    and method)."""
    from ..family import build_target

    names = {TARGETS[m].target for m in cfg.methods if m in TARGETS}
    out: dict[str, float] = {}
    with torch.no_grad():
        if "adl" in names:
            adl = build_target("adl", num_bins=cfg.num_bins)
            out["adl_target"] = _median_time(lambda: adl(None, disp), 1)
        dense = sorted(names - {"midas", "adl"})
        if dense:
            m = len(cfg.member_archs) * len(cfg.member_seeds)
            vols, _label = synthetic_volumes(m, cfg.num_bins, cfg.height, cfg.width)
            total = 0.0
            for name in dense:
                target = build_target(name)
                total += _median_time(lambda: target(vols, disp[:1]), 1, 0)  # noqa: B023
            out["dense_target"] = total / len(dense)
    return out


def calibrate(
    cfg: DemoConfig, run_on: Callable[[Callable[..., Any], list[tuple[Any, ...]]], list[Any]] | None = None
) -> dict[str, float]:
    """Measure this machine for :func:`estimate_seconds`.

    Args:
        cfg: The settings.
        run_on: Runs ``fn(*args)`` for each of the ``cfg.workers`` argument tuples at the same
            time, in the workers that will run the pipeline (``Runner.map``); ``None``: one
            worker, here.

    Returns:
        :func:`calibrate_worker`'s keys, each the mean over the workers, and ``workers`` (how
        many ran at once) and ``seconds`` (the calibration's wall time).
    """
    t0 = time.perf_counter()
    near = Path(cfg.out).resolve().parent  # the disk the run writes to
    while not near.is_dir():
        near = near.parent
    with tempfile.TemporaryDirectory(prefix=".midas_calibration_", dir=near) as scratch:
        if run_on is None or cfg.workers == 1:
            per_worker = [calibrate_worker(cfg, 0, scratch)]
        else:
            args = [(cfg, i, scratch, cfg.workers) for i in range(cfg.workers)]
            per_worker = run_on(calibrate_worker, args)
    out = {k: statistics.fmean(r[k] for r in per_worker) for k in per_worker[0]}
    out["workers"] = float(len(per_worker))
    out["seconds"] = time.perf_counter() - t0
    return out


def schedule(times: list[float], workers: int) -> float:
    """Wall time of greedy list scheduling of the job times on ``workers`` slots."""
    slots = [0.0] * max(1, min(workers, len(times) or 1))
    for t in sorted(times, reverse=True):
        slots[slots.index(min(slots))] += t
    return max(slots)


def _eval_seconds(cfg: DemoConfig, calib: dict[str, float]) -> float:
    """One network's evaluation: ``calib["eval"]`` at ``cfg.eval_scale``, and at full
    resolution scaled by pixels x bins."""
    sizes = {"quarter": 125 * 185, "half": 250 * 370, "full": 500 * 741}
    seconds = calib["eval"]
    if cfg.full_resolution:
        ratio = sizes["full"] * cfg.full_bins / (sizes[cfg.eval_scale] * cfg.num_bins)
        seconds *= 1 + ratio
    return seconds


def estimate_seconds(cfg: DemoConfig, calib: dict[str, float]) -> dict[str, float]:
    """Estimated wall seconds per stage from :func:`calibrate`'s measurements.

    The measured times were taken with ``calib["workers"]`` processes busy at once, so a job's
    time is its steps times the measured step of its loss (x 1.05 for the data handling the
    calibration leaves out; a MIDAS student also reads a target per sample), plus its
    evaluation; jobs are scheduled greedily on ``cfg.workers``. Each
    MIDAS method of ``cfg.methods`` generates its own targets
    (:data:`~midas_loss.toy.config.TARGETS`): per image its members' forward passes and the
    target (``calib["target"]``, scaled to its number of members), the images split over the
    workers, plus a process start-up. The ``.npy`` targets (ADL, distillation) share one pass
    over the images, with the whole ensemble's forward passes when a distillation method is
    among them. A process start-up counts :data:`STARTUP_PAIRS` x ``calib["pair"]``.

    Args:
        cfg: The settings.
        calib: :func:`calibrate`'s result.

    Returns:
        Seconds per stage (``data``, ``ensemble``, ``targets``, ``students``) and their
        ``total``.
    """
    n = max(1, cfg.workers)
    startup = STARTUP_PAIRS * calib["pair"] if n > 1 else 0.0  # one worker: in this process
    eval_one = _eval_seconds(cfg, calib)
    m_all = len(cfg.member_archs) * len(cfg.member_seeds)
    members = [
        cfg.member_steps * calib[f"step_{a}"] * 1.05 + eval_one
        for a in cfg.member_archs
        for _ in cfg.member_seeds
    ]
    everyone = [(a, s) for a in cfg.member_archs for s in cfg.member_seeds]
    gen = 0.0
    npy: list[str] = []
    for m in cfg.methods:
        spec = TARGETS.get(m)
        if spec is None:
            continue
        if spec.target != "midas":
            npy.append(spec.target)
            continue
        used = spec_members(spec.members, cfg.member_archs, cfg.member_seeds)
        per_image = sum(calib[f"forward_{a}"] for a, _ in used)
        per_image += calib["target"] * len(used) / m_all + calib["write"] + calib["read"]
        gen += cfg.train_pairs * per_image / n + startup
    if npy:  # one pass: the members once (for distillation), every .npy target of an image
        dense = sum(name in DISTILLATION for name in npy)
        per_image = calib["write"] * len(npy)
        if dense:
            per_image += sum(calib[f"forward_{a}"] for a, _ in everyone)
            per_image += dense * calib["dense_target"]
        if "adl" in npy:
            per_image += calib["adl_target"] / cfg.batch_size
        gen += cfg.train_pairs * per_image / n
    def student(m: str) -> float:
        kind = TARGETS[m].target if m in TARGETS else None
        if kind in ("midas", "adl"):  # the mixture loss; MIDAS also reads its targets
            step = calib["step_mixture"] + (cfg.batch_size * calib["read"] if kind == "midas" else 0)
        else:
            step = calib[f"step_{cfg.student_arch}"]
        return cfg.steps * step * 1.05 + eval_one

    students = [student(m) for m in cfg.methods for _ in cfg.seeds]
    est = {
        "data": cfg.train_pairs * calib["pair"] / n,
        "ensemble": schedule(members, n),
        "targets": gen,
        "students": schedule(students, n),
    }
    est["total"] = sum(est.values())
    return est


def describe(cfg: DemoConfig, calib: dict[str, float], est: dict[str, float]) -> list[str]:
    """The lines the run prints first: its plan, the calibration and the estimate."""
    n_members = len(cfg.member_archs) * len(cfg.member_seeds)
    measured = ", ".join(
        f"{k} {v:.3f} s" for k, v in calib.items() if k not in ("workers", "seconds")
    )
    return [
        f"  {cfg.train_pairs} toy pairs {cfg.height}x{cfg.width}, D = {cfg.num_bins}; "
        f"ensemble {n_members} x TinyStereoNet(width {cfg.net_width}) "
        f"{'/'.join(cfg.member_archs)} x seeds {list(cfg.member_seeds)}, {cfg.member_steps} "
        f"steps; students {cfg.student_arch}: {len(cfg.methods)} methods x seeds "
        f"{list(cfg.seeds)}, {cfg.steps} steps, batch {cfg.batch_size}; {cfg.workers} worker "
        f"process(es) x {cfg.threads} thread(s)",
        f"  measured here in {calib['seconds']:.0f} s, {calib['workers']:.0f} worker(s) at "
        f"once: {measured}",
        f"  estimated time: ~{est['total'] / 60:.1f} min from now ("
        + ", ".join(f"{k} {v / 60:.1f}" for k, v in est.items() if k != "total")
        + " min)",
    ]
