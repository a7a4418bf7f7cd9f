"""Training and evaluation of the mini-pipeline's networks (internal API of the toy pipeline).

A *job* is a plain dict (picklable, so it runs in a spawned worker) with the keys ``name``,
``arch``, ``width``, ``num_bins``, ``method`` (a key of :data:`~midas_loss.toy.config.LABELS`),
``init_seed``, ``data_seed``, ``steps``, ``batch_size``, ``lr``, ``root``, ``filelist``,
``cache`` and ``num_slots`` (the target cache of the method: a ``midas-loss generate`` cache
and its slots, or a folder of dense targets with ``num_slots = None``; else ``None``),
``resolutions`` (evaluation name -> D) and ``checkpoint`` (where the weights go); optionally
``loss_preset`` (``"paper"``, the default, or ``"official"``: the mixture loss's preset).

The methods of :data:`~midas_loss.toy.config.TARGETS` train on their target
(:func:`midas_loss.build_target` of its name) with the loss its kind asks for
(:func:`midas_loss.loss_for_target`): MIDAS on its ``midas-loss generate`` cache, ADL and the
distillation methods on their ``.npy`` caches (:mod:`midas_loss.toy.targets`).

The initial weights depend only on ``arch``, ``width`` and ``init_seed``, the batches only on
the number of pairs, ``batch_size``, ``steps`` and ``data_seed`` (:func:`batch_order`): jobs
that share these start from the same weights and see the same batches in the same order,
whatever their method.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.masks import valid_disparity
from .config import TARGETS, THRESHOLDS

if TYPE_CHECKING:
    from .motorcycle import StereoPair

__all__ = [
    "batch_order",
    "batch_targets",
    "build_net",
    "constant_rows",
    "evaluate_checkpoint",
    "load_images",
    "load_members",
    "load_net",
    "lr_factor",
    "npy_path",
    "read_npy_targets",
    "scores",
    "train",
]

_DATA_CACHE: dict[str, tuple[Tensor, Tensor, Tensor]] = {}
_PAIR_CACHE: dict[str, StereoPair] = {}


def _motorcycle(resolution: str) -> StereoPair:
    """:func:`~midas_loss.toy.load_motorcycle` at ``resolution``, read once per process (every
    network of a run is evaluated on the same pair; nothing writes to it)."""
    if resolution not in _PAIR_CACHE:
        from .motorcycle import load_motorcycle

        _PAIR_CACHE[resolution] = load_motorcycle(resolution)  # type: ignore[arg-type]
    return _PAIR_CACHE[resolution]


def build_net(arch: str, width: int, num_bins: int, seed: int | None = None) -> torch.nn.Module:
    """A :class:`~midas_loss.toy.TinyStereoNet` with 8 correlation groups (internal API).

    Args:
        arch: ``"gwc"`` or ``"concat"``.
        width: Feature width.
        num_bins: Disparity bins D.
        seed: Initialisation seed (``None``: torch's global generator).
    """
    from .net import TinyStereoNet

    return TinyStereoNet(num_bins, width, 8, arch=arch, seed=seed)  # type: ignore[arg-type]


def load_net(path: str, num_bins: int | None = None) -> torch.nn.Module:
    """A network saved by :func:`train`, in evaluation mode (internal API).

    Args:
        path: Checkpoint file.
        num_bins: D of the rebuilt network (the weights do not depend on D); ``None``: the
            checkpoint's.
    """
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    net = build_net(ckpt["arch"], int(ckpt["width"]), int(num_bins or ckpt["num_bins"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval()


def load_members(paths: Sequence[str | os.PathLike[str]]) -> list[torch.nn.Module]:
    """The ensemble members saved by the pipeline, in evaluation mode (inputs in [0, 1]).

    Args:
        paths: Checkpoint files (``checkpoints/member_*.pt``).

    Returns:
        One :class:`~midas_loss.toy.TinyStereoNet` per file.
    """
    return [load_net(os.fspath(p)) for p in paths]


def load_images(root: str, filelist: str) -> tuple[Tensor, Tensor, Tensor]:
    """All pairs of a file list in memory, cached per process (the last list read).

    Args:
        root: Folder the list's paths are relative to.
        filelist: The file list (with disparities).

    Returns:
        Left and right images (uint8) and disparities (float32).

    Shape:
        - output: (N, 3, H, W), (N, 3, H, W), (N, H, W)
    """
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


def lr_factor(step: int, total: int) -> float:
    """Learning-rate factor at ``step`` of ``total``: linear warm-up over 5 % of the steps, then
    cosine decay to 0.05."""
    warm = max(1, total // 20)
    if step < warm:
        return (step + 1) / warm
    t = (step - warm) / max(1, total - warm)
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))


def batch_order(n: int, batch_size: int, steps: int, seed: int) -> list[Tensor]:
    """The training batches: indices into the ``n`` pairs, one tensor per step.

    Epochs are random permutations (``torch.randperm`` from a generator seeded with ``seed``);
    a batch never spans two epochs (the rest of an epoch that cannot fill a batch is skipped).

    Args:
        n: Number of training pairs.
        batch_size: Pairs per batch.
        steps: Number of batches.
        seed: The data seed.

    Returns:
        ``steps`` index tensors of ``min(batch_size, n)`` entries.
    """
    gen = torch.Generator().manual_seed(int(seed))
    order, pos, out = torch.randperm(n, generator=gen), 0, []
    for _ in range(steps):
        if pos + batch_size > n:
            order, pos = torch.randperm(n, generator=gen), 0
        out.append(order[pos : pos + batch_size])
        pos += batch_size
    return out


def train(
    job: dict[str, Any],
    report: Callable[[str, int], None] | None = None,
    on_batch: Callable[[int, Tensor, torch.nn.Module], None] | None = None,
) -> torch.nn.Module:
    """Train the network of a job (see the module docstring) and save its checkpoint.

    Args:
        job: The job.
        report: Called with ``(job name, steps done since the last call)`` about 50 times.
        on_batch: Called with ``(step, batch indices, network)`` before each step's forward
            pass (at step 0 the network holds its initial weights).

    Returns:
        The trained network, in evaluation mode.
    """
    from ..estimators import soft_argmin
    from ..losses import LaplacianCE

    d = int(job["num_bins"])
    net = build_net(job["arch"], job["width"], d, seed=job["init_seed"]).train()
    opt = torch.optim.Adam(net.parameters(), lr=job["lr"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, job["steps"]))
    method = job["method"]
    lefts, rights, disps = load_images(job["root"], job["filelist"])
    batch_target = batch_targets(job, d, len(disps)) if method in TARGETS else None
    laplace_ce = LaplacianCE(d, from_logits=True)
    batches = batch_order(len(disps), int(job["batch_size"]), int(job["steps"]), job["data_seed"])
    report_every = max(1, job["steps"] // 50)
    reported = 0
    for step, idx in enumerate(batches):
        if on_batch is not None:
            on_batch(step, idx, net)
        left = lefts[idx].float().div_(255.0)
        right = rights[idx].float().div_(255.0)
        disp = disps[idx]
        prob, logits = net(left, right, return_logits=True)
        if method == "smooth_l1":
            valid = valid_disparity(disp, d)
            safe = torch.where(valid, disp, torch.zeros_like(disp))
            per_pixel = F.smooth_l1_loss(
                soft_argmin(prob, check_values=False), safe, reduction="none"
            )
            loss = (per_pixel * valid).sum() / valid.sum().clamp_min(1)
        elif method == "laplacian_ce":
            loss = laplace_ce(logits, disp)
        else:
            if batch_target is None:  # pragma: no cover - set above for these methods
                raise RuntimeError(f"method {method!r}: no target")
            target_of, target_loss = batch_target
            loss = target_loss(logits, target_of(idx), disp)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % report_every == 0 or step + 1 == job["steps"]:
            if report is not None:
                report(job["name"], step + 1 - reported)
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


def batch_targets(
    job: dict[str, Any], num_bins: int, num_pairs: int
) -> tuple[Callable[[Tensor], Tensor], torch.nn.Module]:
    """The target of a batch and the loss its kind asks for, for a job of a method of
    :data:`~midas_loss.toy.config.TARGETS` (internal API).

    Args:
        job: The job (its ``method``, ``cache``, ``num_slots``, ``loss_preset``, data).
        num_bins: D.
        num_pairs: The number of training pairs (the cache must hold as many).

    Returns:
        A function of the batch's indices (into the file list) that returns its target, and
        ``loss_for_target(build_target(name), D, from_logits=True, preset=...)``.

    Raises:
        ValueError: The job's cache holds another number of samples than the file list.
    """
    from ..family import build_target, loss_for_target

    spec = TARGETS[job["method"]]
    module = build_target(spec.target, **({"num_bins": num_bins} if spec.target == "adl" else {}))
    loss = loss_for_target(
        module, num_bins, from_logits=True, preset=job.get("loss_preset", spec.preset)
    )
    cache = job["cache"]
    if spec.target != "midas":  # one .npy per image
        found = len(list(Path(cache).glob("[0-9]*[0-9].npy")))
        if found != num_pairs:
            raise ValueError(f"{cache}: expected {num_pairs} targets, got {found}")
        return (lambda idx: read_npy_targets(cache, idx)), loss
    from ..io import StereoTargetDataset

    targets = StereoTargetDataset(
        job["filelist"], job["root"], cache, None, normalize="unit", num_slots=job["num_slots"]
    )
    if len(targets) != num_pairs:
        raise ValueError(f"{cache}: expected {num_pairs} samples, got {len(targets)}")
    return (lambda idx: torch.stack([targets[int(i)][3] for i in idx])), loss


def npy_path(cache: str | os.PathLike[str], index: int) -> Path:
    """The ``.npy`` target of training image ``index`` (its row in the file list) in ``cache``."""
    return Path(cache) / f"{index:06d}.npy"


def read_npy_targets(cache: str | os.PathLike[str], indices: Any) -> Tensor:
    """The cached ``.npy`` targets of a batch.

    Args:
        cache: The cache folder (:func:`midas_loss.toy.targets.write_npy_targets`).
        indices: The images' rows in the file list (a tensor or a sequence of ints).

    Returns:
        float32 targets.

    Shape:
        - output: (B, D, H, W) or (B, K, 3, H, W)
    """
    return torch.stack([torch.from_numpy(np.load(npy_path(cache, int(i)))) for i in indices])


def scores(pred: Tensor, gt: Tensor, num_bins: int) -> dict[str, float]:
    """EPE and > 1/2/3 px rates (%) of one prediction over its valid ground truth.

    Args:
        pred: Predicted disparity.
        gt: Ground truth; valid where finite, ``> 0`` and ``< num_bins``.
        num_bins: D.

    Returns:
        ``{"epe": ..., "bad_1": ..., "bad_2": ..., "bad_3": ...}``.

    Shape:
        - pred, gt: (H, W)
    """
    from ..metrics import bad_pixel_rate, epe

    out = {"epe": float(epe(pred[None], gt[None], max_disp=num_bins))}
    for t in THRESHOLDS:
        out[f"bad_{t:g}"] = float(bad_pixel_rate(pred[None], gt[None], t, max_disp=num_bins))
    return out


@torch.no_grad()
def evaluate_checkpoint(
    checkpoint: str, resolutions: dict[str, int]
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Score a saved network on the Motorcycle pair, with soft-argmin and with DME.

    Args:
        checkpoint: Checkpoint file.
        resolutions: Evaluation resolution (``"half"``, ``"full"``) -> D.

    Returns:
        ``{resolution: {estimator: scores}}`` and the predicted maps (float16) keyed
        ``"<resolution>/<estimator>"``.
    """
    from ..estimators import dme, soft_argmin

    out: dict[str, Any] = {}
    maps: dict[str, np.ndarray] = {}
    for res, bins in resolutions.items():
        pair = _motorcycle(res)
        net = load_net(checkpoint, bins)
        prob = net(pair.left[None], pair.right[None])
        preds = {"soft_argmin": soft_argmin(prob)[0], "dme": dme(prob)[0]}
        out[res] = {k: scores(v, pair.disparity, bins) for k, v in preds.items()}
        for k, v in preds.items():
            maps[f"{res}/{k}"] = v.numpy().astype(np.float16)
    return out, maps


def constant_rows(train_disp: Tensor, resolutions: dict[str, int]) -> dict[str, Any]:
    """Scores of the two constant predictors (training median, test median as an oracle).

    Args:
        train_disp: The training disparities.
        resolutions: Evaluation resolution -> D.

    Returns:
        ``{name: {resolution: {"soft_argmin": scores, "dme": scores, "value": constant}}}``.

    Shape:
        - train_disp: any
    """
    rows: dict[str, Any] = {"constant (train median)": {}, "constant (test median, oracle)": {}}
    train_median = float(train_disp[torch.isfinite(train_disp)].median())
    for res, bins in resolutions.items():
        gt = _motorcycle(res).disparity
        ok = valid_disparity(gt, bins)
        for name, value in (
            ("constant (train median)", train_median),
            ("constant (test median, oracle)", float(gt[ok].median())),
        ):
            s = scores(torch.full_like(gt, value), gt, bins)
            rows[name][res] = {"soft_argmin": s, "dme": s, "value": value}
    return rows
