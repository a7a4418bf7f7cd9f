"""The CPU mini-reproduction of MIDAS: the whole pipeline at toy scale, on bundled data.

Stages (``python examples/mini_pipeline.py`` or ``midas-loss demo``):

1. **data**: render ``train_pairs`` procedural stereo pairs (:mod:`midas_loss.toy.scenes`) and
   write them to disk as PNG + PFM with a file list (:func:`~midas_loss.toy.write_toy_dataset`).
2. **ensemble**: pre-train the members (``member_archs`` x ``member_seeds``
   :class:`~midas_loss.toy.TinyStereoNet`) with :class:`~midas_loss.losses.LaplacianCE`.
3. **targets**: run the real command line, ``python -m midas_loss generate`` (under
   ``torch.distributed.run`` with one process per worker when ``workers > 1``), on the written
   data set with the trained members, once per MIDAS method (:data:`~midas_loss.toy.config.TARGETS`):
   the paper preset (MIDAS) and ``--min-pts 1``, which for the default ``min_pts = 2`` is
   exactly MIDAS *without biased-knowledge filtering* (with ``min_pts = 2`` a DBSCAN noise
   point is a point with no neighbour within the radius; with ``min_pts = 1`` such a point is
   a cluster of its own, which is what ``drop_noise=False`` keeps; every other cluster is
   unchanged); in the study also ``--preset official`` and the paper preset from smaller
   ensembles (:func:`~midas_loss.toy.config.spec_members`: the 2-member ablation, the grid of
   the paper's Table 5); with distillation methods the dense targets, one ``.npy`` per image
   (:mod:`~midas_loss.toy.targets`).
4. **students**: train one student per method and seed, from the same initialisation and data
   order per seed (:func:`student_jobs`): smooth-L1 on soft-argmin (PSMNet's loss),
   ``LaplacianCE`` (the uni-modal target), and every method of
   :data:`~midas_loss.toy.config.TARGETS` on its target with the loss its kind asks for
   (:func:`midas_loss.loss_for_target`): ``MixtureLaplacianCE`` on the MIDAS caches (read back
   through :class:`~midas_loss.io.StereoTargetDataset`; the official preset's with
   ``preset="official"``) and on ADL's target (built from the label in the step,
   ``normalize=False``), ``DistributionCE`` on the dense distillation targets.
5. **evaluation**: every member and student on the real Middlebury 2014 Motorcycle pair that
   scikit-image ships (:func:`~midas_loss.toy.load_motorcycle`), at half resolution with D = 48
   and at full resolution with D = ``full_bins`` (the weights do not depend on D), with
   soft-argmin and with DME; EPE and > 1/2/3 px rates over the pixels with ground truth. Two
   constant predictors are reported for scale: the median training disparity (the same value
   in pixels at both resolutions) and, marked as an oracle, the median of the test image's own
   ground truth.
6. **summary**: each method's paired EPE difference to LaplacianCE over the seeds with its 95 %
   t-interval, and whether it is larger than its noise (:func:`~midas_loss.toy.report.summarize`).

Networks train side by side in ``workers`` processes with one thread each (on two cores this
gives more throughput than one process with two threads). Nothing is tuned on the test image:
all settings are fixed before it is loaded, and every number that comes out is reported.

Outputs under ``out``: ``data/`` (the training set), ``cache_*/`` (targets),
``checkpoints/``, ``finished.jsonl`` (each network's scores as it finishes, one JSON line per
network: what survives a run that stops), ``results.json`` (configuration, timings, every
number per seed),
``table.md`` (the printed tables) and ``figures/*.png`` (disparity and error maps, needs
matplotlib). With ``study=True`` (``--study``) also the paired statistics against the
``compare_to`` arms (:mod:`~midas_loss.toy.stats`): ``results.json["study"]`` (the first) and
``["comparisons"]`` (the others), ``study.md`` and ``figures/study_<resolution>.png``
(:mod:`~midas_loss.toy.study`).

Modules: :mod:`~midas_loss.toy.config` (settings), :mod:`~midas_loss.toy.training` (networks,
training, evaluation), :mod:`~midas_loss.toy.runner` (worker processes, time estimate, target
command line), :mod:`~midas_loss.toy.targets` (the ensemble module, the dense targets),
:mod:`~midas_loss.toy.report` (tables, figures); this module runs the stages.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from ..core.progress import Progress
from .config import LABELS, METHODS, PRESETS, TARGETS, DemoConfig
from .report import (
    format_summary,
    format_tables,
    jsonable,
    summarize,
    write_figures,
    write_text,
)
from .runner import (
    Runner,
    calibrate,
    describe,
    estimate_seconds,
    generate_targets,
    num_slots,
    run_job,
    write_shard,
)
from .stats import compare_arms
from .study import format_study, write_study_figures
from .targets import (
    NPY_TARGETS,
    ensemble_function,
    write_ensemble_module,
    write_npy_targets,
)
from .training import constant_rows, load_images

__all__ = ["METHODS", "PRESETS", "DemoConfig", "base_job", "run_pipeline", "student_jobs"]


def base_job(cfg: DemoConfig, filelist: Path, resolutions: dict[str, int]) -> dict[str, Any]:
    """The keys that every job of a run shares (:mod:`midas_loss.toy.training`).

    Args:
        cfg: The settings.
        filelist: The training file list (its folder is the data root).
        resolutions: Evaluation resolution -> D.

    Returns:
        Data, network width, D, optimiser, batch size, evaluation; no target cache.
    """
    return {
        "root": str(filelist.parent),
        "filelist": str(filelist),
        "num_bins": cfg.num_bins,
        "width": cfg.net_width,
        "lr": cfg.lr,
        "batch_size": cfg.batch_size,
        "resolutions": resolutions,
        "cache": None,
        "num_slots": None,
    }


def student_jobs(
    cfg: DemoConfig, out: Path, base: dict[str, Any], slots: dict[str, int]
) -> list[dict[str, Any]]:
    """The students' jobs (:mod:`midas_loss.toy.training`), seed by seed, method by method.

    Every method of a seed gets ``init_seed = data_seed = seed``: the same initial weights
    and the same batches in the same order; only the loss (and its targets) differ.

    Args:
        cfg: The settings.
        out: The output folder (checkpoints, target caches).
        base: The keys every job shares (data, network width, D, optimiser, evaluation).
        slots: Method -> slots K of its ``midas-loss generate`` cache (every MIDAS method of
            ``cfg.methods``).

    Returns:
        One job per seed and method.
    """
    jobs = []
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
            if m in TARGETS:
                spec = TARGETS[m]
                job.update(
                    cache=str(out / spec.cache), num_slots=slots.get(m), loss_preset=spec.preset
                )
            jobs.append(job)
    return jobs


def run_pipeline(
    config: DemoConfig | None = None,
    *,
    log: Callable[[str], None] | None = None,
    dry_run: bool = False,
    command: str | None = None,
    generate: Callable[[list[str]], int] | None = None,
) -> dict[str, Any]:
    """Run the whole mini-pipeline (see the module docstring) and write its outputs.

    Args:
        config: The settings (default :data:`PRESETS` ``["default"]``).
        log: Where messages go (default ``print``).
        dry_run: Only calibrate and print the plan and time estimate.
        command: The command line that started the run (recorded in the outputs).
        generate: ``midas-loss generate``'s entry point, to build the targets in this process
            with one worker (see :func:`~midas_loss.toy.runner.generate_targets`; default: a
            subprocess).

    Returns:
        Everything ``results.json`` holds: configuration, estimate, stage timings, per-run
        scores, the tables (``"tables"``) and the figure paths.
    """
    cfg = PRESETS["default"] if config is None else config
    if not isinstance(cfg, DemoConfig):
        raise TypeError(f"config: expected a DemoConfig, got {type(cfg).__name__}")
    say = log or (lambda m: print(m, flush=True))
    out = Path(cfg.out).resolve()
    resolutions = {cfg.eval_scale: cfg.num_bins}
    if cfg.full_resolution:
        resolutions["full"] = cfg.full_bins
    n_members, n_students = len(cfg.member_archs) * len(cfg.member_seeds), len(cfg.methods) * len(cfg.seeds)
    runner = Runner(cfg.workers, cfg.threads)
    try:
        calib = calibrate(
            cfg, lambda fn, a: runner.map(fn, a, Progress(len(a), "calibration", enabled=False))
        )
    except BaseException:
        runner.close()
        raise
    est = estimate_seconds(cfg, calib)
    say(f"midas-loss {'study' if cfg.study else 'mini-pipeline'} -> {out}")
    for line in describe(cfg, calib, est):
        say(line)
    if dry_run:
        runner.close()
        return {"config": asdict(cfg), "calibration": calib, "estimate": est}

    out.mkdir(parents=True, exist_ok=True)
    for sub in ("checkpoints", "figures"):
        (out / sub).mkdir(exist_ok=True)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    finished = out / "finished.jsonl"
    finished.unlink(missing_ok=True)

    def record(jobs: list[dict[str, Any]]) -> Callable[[int, dict[str, Any]], None]:
        """Append each finished network's scores to ``finished.jsonl`` (kept if the run stops)."""

        def write(i: int, res: dict[str, Any]) -> None:
            j = jobs[i]
            line = {"name": j["name"], "method": j["method"], "seed": j["init_seed"], "scores": res["scores"]}
            with open(finished, "a") as f:
                f.write(json.dumps(jsonable({**line, "train_seconds": res["train_seconds"]})) + "\n")

        return write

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
        bar = Progress(cfg.train_pairs, "1/4 data", unit="pair", enabled=cfg.progress, every=15)
        runner.map(
            write_shard,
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

        base = base_job(cfg, filelist, resolutions)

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
        bar = Progress(
            n_members * cfg.member_steps,
            "2/4 ensemble (LaplacianCE)",
            unit="step",
            enabled=cfg.progress,
            every=15,
        )
        member_res = runner.map(run_job, [(j,) for j in member_jobs], bar, done=record(member_jobs))
        bar.close()
        timings["ensemble"] = time.perf_counter() - t0

        # 3. targets: the real command line for MIDAS, the dense distillation targets
        t0 = time.perf_counter()
        ckpts = {(j["arch"], j["init_seed"] - 1000): j["checkpoint"] for j in member_jobs}
        ens_py = write_ensemble_module(cfg, out, ckpts)
        slots: dict[str, int] = {}
        for m in cfg.methods:
            if m not in TARGETS or TARGETS[m].target != "midas":
                continue
            spec = TARGETS[m]
            say(f"3/4 targets ({LABELS[m]}):")
            cache = out / spec.cache
            generate_targets(
                cfg, out, filelist, cache, f"{ens_py}:{ensemble_function(m)}", list(spec.args), say, generate
            )
            slots[m] = num_slots(cache)
        npy = {
            TARGETS[m].target: str(out / TARGETS[m].cache)
            for m in cfg.methods
            if m in TARGETS and TARGETS[m].target in NPY_TARGETS
        }
        if npy:
            say(f"3/4 targets ({', '.join(npy)}): one .npy per image")
            bar = Progress(
                cfg.train_pairs, "3/4 targets (.npy)", unit="image", enabled=cfg.progress, every=15
            )
            args = (str(data), str(filelist), list(ckpts.values()), npy)
            runner.map(write_npy_targets, [(*args, s, cfg.num_bins) for s in shards], bar)
            bar.close()
        timings["targets"] = time.perf_counter() - t0

        # 4. students
        t0 = time.perf_counter()
        jobs = student_jobs(cfg, out, base, slots)
        say(f"4/4 students: {n_students} x {cfg.steps} steps, then evaluation on Motorcycle")
        bar = Progress(
            n_students * cfg.steps, "4/4 students", unit="step", enabled=cfg.progress, every=15
        )
        student_res = runner.map(run_job, [(j,) for j in jobs], bar, done=record(jobs))
        bar.close()
        timings["students"] = time.perf_counter() - t0
    finally:
        runner.close()

    _l, _r, train_disp = load_images(str(data), str(filelist))
    from .motorcycle import load_motorcycle

    sizes = {res: list(load_motorcycle(res).disparity.shape) for res in resolutions}  # type: ignore[arg-type]
    results: dict[str, Any] = {
        "command": command,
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
        "num_slots": slots,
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
            for j, r in zip(jobs, student_res, strict=True)
        ],
        "constants": constant_rows(train_disp, resolutions),
    }
    results["scores_by_name"] = {r["name"]: r["scores"] for r in member_res + student_res}
    maps = {r["name"]: r["maps"] for r in member_res + student_res}
    t0 = time.perf_counter()
    results["figures"] = write_figures(results, maps, out, say) if cfg.figures else []
    if cfg.study:
        base, *others = cfg.compare_to
        results["study"] = compare_arms(results["students"], list(resolutions), baseline=base)
        results["comparisons"] = {
            b: compare_arms(results["students"], list(resolutions), baseline=b) for b in others
        }
        if cfg.figures:
            results["figures"] += write_study_figures(results, out, say)
    results["summary"] = summarize(results["students"], list(resolutions))
    timings["report"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    results["seconds"] = timings
    cells = "cells: mean ± half-range over seeds (EPE in px, >N px in % of pixels with ground truth)"
    summary = format_summary(results["summary"]) if results["summary"] else ""
    results["tables"] = format_tables(results)
    write_text(out / "results.json", json.dumps(jsonable(results), indent=1))
    write_text(out / "table.md", "\n".join([results["tables"], cells, "", summary]).rstrip() + "\n")
    say("\n" + results["tables"] + "\n" + cells + ("\n\n" + summary if summary else ""))
    if cfg.study:
        write_text(out / "study.md", format_study(results))
        say("")
        say((out / "study.md").read_text())
    say(
        "time: "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items())
        + f" (estimate {est['total'] / 60:.1f} min; calibration {calib['seconds']:.0f} s before it)"
    )
    figs = f", {len(results['figures'])} figures in {out / 'figures'}" if results["figures"] else ""
    study = f", {out / 'study.md'}" if cfg.study else ""
    say(f"wrote {out / 'results.json'}, {out / 'table.md'}{study}{figs}")
    return results
