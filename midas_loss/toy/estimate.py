"""The mini-pipeline's time estimate (internal API of the toy pipeline): :func:`calibrate`
times a few training steps, forward passes and target builds on this machine,
:func:`estimate_seconds` turns them into seconds per stage (greedy :func:`schedule` of the
jobs on the workers).
"""

from __future__ import annotations

import time

import torch

from ..distillation import DISTILLATION_METHODS as DISTILLATION
from .config import TARGETS, DemoConfig, spec_members
from .training import build_net

__all__ = ["calibrate", "estimate_seconds", "schedule"]


def calibrate(cfg: DemoConfig) -> dict[str, float]:
    """Seconds per training step (per architecture, one thread), per member forward pass, and,
    when ``cfg.methods`` train on them, per ADL target of a batch (``adl_target``) and per
    dense distillation target of an image (``dense_target``, the mean over the methods)."""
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
            net = build_net(arch, cfg.net_width, cfg.num_bins, seed=0)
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
        out.update(_calibrate_targets(cfg, disp, g))
        return out
    finally:
        torch.set_num_threads(old)


def _calibrate_targets(cfg: DemoConfig, disp: torch.Tensor, g: torch.Generator) -> dict[str, float]:
    """Seconds of the ``.npy`` targets of the study (ADL's per batch, a dense one per image
    and method)."""
    from ..family import build_target

    names = {TARGETS[m].target for m in cfg.methods if m in TARGETS}
    out: dict[str, float] = {}
    with torch.no_grad():
        if "adl" in names:
            adl = build_target("adl", num_bins=cfg.num_bins)
            times = []
            for _ in range(2):
                t0 = time.perf_counter()
                adl(None, disp)
                times.append(time.perf_counter() - t0)
            out["adl_target"] = min(times)
        dense = sorted(names - {"midas", "adl"})
        if dense:
            m = len(cfg.member_archs) * len(cfg.member_seeds)
            shape = (1, cfg.num_bins, cfg.height, cfg.width)
            vols = [torch.softmax(torch.randn(shape, generator=g), 1) for _ in range(m)]
            total = 0.0
            for name in dense:
                target = build_target(name)
                t0 = time.perf_counter()
                target(vols, disp[:1])
                total += time.perf_counter() - t0
            out["dense_target"] = total / len(dense)
    return out


def schedule(times: list[float], workers: int) -> float:
    """Wall time of greedy list scheduling of the job times on ``workers`` slots."""
    slots = [0.0] * max(1, min(workers, len(times) or 1))
    for t in sorted(times, reverse=True):
        slots[slots.index(min(slots))] += t
    return max(slots)


def estimate_seconds(cfg: DemoConfig, calib: dict[str, float]) -> dict[str, float]:
    """Estimated wall seconds per stage from :func:`calibrate`'s measurements.

    A cost model: the measured step and forward times, scaled by fixed per-stage constants
    (seconds per rendered pair, seconds per generated image and member for the target, an
    evaluation as a multiple of a forward pass, throughput lost per extra busy core) and
    scheduled greedily on ``cfg.workers``. Each MIDAS method of ``cfg.methods`` generates its
    own targets (:data:`~midas_loss.toy.config.TARGETS`) with its members' forward passes; the
    ``.npy`` targets (ADL, distillation) share one pass over the images, with the whole
    ensemble's forward passes when a distillation method is among them
    (``calib["dense_target"]`` per image and method, ``calib["adl_target"]`` per batch).

    Args:
        cfg: The settings.
        calib: :func:`calibrate`'s result.

    Returns:
        Seconds per stage (``startup``, ``data``, ``ensemble``, ``targets``, ``students``) and
        their ``total``.
    """
    par = 1.0 if cfg.workers == 1 else 1.0 / 0.9
    px = cfg.height * cfg.width / (64 * 128)
    data = (
        schedule([0.05 * px * cfg.train_pairs / max(1, cfg.workers)] * cfg.workers, cfg.workers)
        * par
    )
    eval_px = {"half": 1.0, "quarter": 0.25}[cfg.eval_scale]
    eval_one = 60 * calib[f"forward_{cfg.student_arch}"] / px * (eval_px + 4 * cfg.full_resolution)
    members = [
        cfg.member_steps * calib[f"step_{a}"] + eval_one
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
        per_image = sum(calib[f"forward_{a}"] for a, _ in used) + 0.025 * px * len(used)
        gen += cfg.train_pairs * per_image / cfg.workers * par + 8.0
    if npy:  # one pass: the members once (for distillation), every .npy target of an image
        dense = sum(name in DISTILLATION for name in npy)
        per_image = 0.005 * px * len(npy)
        if dense:
            per_image += sum(calib[f"forward_{a}"] for a, _ in everyone)
            per_image += dense * calib["dense_target"]
        if "adl" in npy:
            per_image += calib["adl_target"] / cfg.batch_size
        gen += cfg.train_pairs * per_image / cfg.workers * par + 3.0
    step = cfg.steps * calib[f"step_{cfg.student_arch}"] * 1.05
    students = [
        step + eval_one + (cfg.steps * 0.0005 * px * cfg.batch_size if m in TARGETS else 0.0)
        for m in cfg.methods
        for _ in cfg.seeds
    ]
    est = {
        "startup": 5.0 if cfg.workers > 1 else 0.0,
        "data": data,
        "ensemble": schedule(members, cfg.workers) * par,
        "targets": gen,
        "students": schedule(students, cfg.workers) * par,
    }
    est["total"] = sum(est.values())
    return est
