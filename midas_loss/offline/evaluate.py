"""Cross-domain evaluation: the protocol of the paper's Table 1 and its runner.

The paper trains on SceneFlow and evaluates one fixed checkpoint on the *training* sets of
four unseen domains, each with its own bad-pixel threshold (:data:`PROTOCOL`):

* KITTI 2015 and KITTI 2012: > 3 px, region ``occ`` (every pixel with ground truth); EPE, D1.
* Middlebury (half resolution): > 2 px, region ``noc`` (``mask0nocc.png == 255``); EPE.
* ETH3D: > 1 px, region ``noc`` (``mask0nocc.png == 255``); EPE.

The default regions are those of the MIDAS authors' evaluator (``disp_occ`` file lists on
KITTI, the non-occlusion masks on Middlebury and ETH3D); ``region=`` evaluates every data set on
``"occ"`` or ``"noc"`` instead. A pixel counts when its ground truth is finite, > 0, below
``max_disp`` (default: the D of the model's volume, since bins 0..D-1 cannot reach further) and
inside the region.

Per pair: the images are normalised, zero-padded at the top and on the right to a multiple of
``pad_to`` (:func:`midas_loss.offline.inference.pad_to_multiple`, as the upstream test loaders
do), the model's volume (B, D, H', W') is cropped back to the image (the top rows and the right
columns removed), the estimator (``dme`` | ``soft_argmin`` | ``argmax``) gives the disparity, and
:class:`midas_loss.metrics.StereoMetrics` accumulates EPE, the bad-pixel rate and D1. With
``average="images"`` (default, the authors' evaluator) every image weighs the same; with
``"pixels"`` every pixel does.

The results, the table, the JSON and, with several models, the mean-rank column of Table 1 are
in :mod:`midas_loss.offline.report`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from ..core.checks import check_choice, check_number, check_optional_int
from ..core.progress import Progress
from ..datasets import DATASETS, REGIONS, Region, StereoBenchmark, get_dataset
from ..io.images import Normalize, image_to_tensor
from ..metrics import StereoMetrics
from .inference import ESTIMATORS, PRECISIONS, Estimator, Precision, predict_disparity
from .report import DatasetResult, EvaluationReport

__all__ = ["PROTOCOL", "ModelLike", "evaluate"]

Average = Literal["images", "pixels"]

#: Data set -> (bad-pixel threshold in px, default region, reports D1): the paper's protocol.
PROTOCOL: dict[str, tuple[float, str, bool]] = {
    name: (cls.threshold, cls.default_region, cls.reports_d1) for name, cls in DATASETS.items()
}


def _default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


ModelLike = nn.Module | Callable[[Tensor, Tensor], Any]


def evaluate(
    models: Mapping[str, ModelLike] | Sequence[ModelLike],
    datasets: Sequence[str | StereoBenchmark] = tuple(DATASETS),
    *,
    roots: Mapping[str, str | os.PathLike[str]] | None = None,
    region: Region | None = None,
    dataset_options: Mapping[str, Mapping[str, Any]] | None = None,
    estimator: Estimator = "dme",
    max_disp: float | None = None,
    pad_to: int = 32,
    normalize: Normalize = "imagenet",
    average: Average = "images",
    precision: Precision = "fp32",
    device: str | torch.device | None = None,
    limit: int | None = None,
    decimals: int = 2,
    progress: bool = True,
) -> EvaluationReport:
    """Evaluate one or more models on the cross-domain benchmarks (see the module docstring).

    Args:
        models: ``{name: model}`` or a sequence (named ``model0``, ``model1``, ...). A model is
            called as ``model(left, right)`` on normalised, padded (B, 3, H', W') pairs and
            returns a probability volume (B, D, H', W'), a sequence whose last entry is one, or
            a disparity (B, H', W'). ``nn.Module`` models are moved to ``device`` and put in
            eval mode.
        datasets: Registry names (``"kitti2015"``, ``"kitti2012"``, ``"middlebury"``,
            ``"eth3d"``) or reader instances.
        roots: ``{name: folder}`` for the named data sets; default their environment variables.
        region: ``"occ"`` or ``"noc"`` for every named data set; ``None``: each one's default.
        dataset_options: ``{name: kwargs}`` passed to the named readers (e.g.
            ``{"middlebury": {"half_from_full": True}}``).
        estimator: ``"dme"`` (MIDAS' inference estimator), ``"soft_argmin"`` or ``"argmax"``.
        max_disp: Exclusive upper bound on the ground truth for a pixel to count; default the
            D of the model's volume (no bound for a model returning a disparity).
        pad_to: Pad the pair (top, right) to a multiple of this.
        normalize: Input normalisation, ``"imagenet"`` or ``"unit"``.
        average: ``"images"`` (per-image means averaged, the authors' evaluator) or
            ``"pixels"``.
        precision: Autocast of the models: ``"fp32"``, ``"bf16"`` or ``"fp16"``.
        device: Default ``"cuda"`` when available, else ``"cpu"``.
        limit: Only the first ``limit`` pairs of each data set.
        decimals: Precision of the table and of the rank comparison.
        progress: Progress bar (tqdm, when installed) on stderr.

    Returns:
        The :class:`EvaluationReport`.
    """
    check_choice("estimator", estimator, tuple(ESTIMATORS))
    check_choice("average", average, ("images", "pixels"))
    check_choice("precision", precision, PRECISIONS)
    check_choice("normalize", normalize, ("imagenet", "unit"))
    if region is not None:
        check_choice("region", region, REGIONS)
    pad_to = int(check_number("pad_to", pad_to, minimum=1, integer=True))
    limit = check_optional_int("limit", limit, minimum=1)
    decimals = int(check_number("decimals", decimals, minimum=0, integer=True))
    if max_disp is not None:
        max_disp = float(check_number("max_disp", max_disp, minimum=0.0, strict_min=True))
    if isinstance(models, Mapping):
        named = [(str(k), v) for k, v in models.items()]
    elif isinstance(models, Sequence) and not isinstance(models, (str, bytes)):
        named = [(f"model{i}", m) for i, m in enumerate(models)]
    else:
        raise TypeError(
            f"models: expected a mapping name -> model or a sequence of models, got "
            f"{type(models).__name__}"
        )
    if not named:
        raise ValueError("models: expected at least one model, got none")
    for n, m in named:
        if not callable(m):
            raise TypeError(f"models[{n!r}]: expected a callable model, got {type(m).__name__}")
    if not datasets:
        raise ValueError("datasets: expected at least one data set, got none")
    dev = torch.device(device if device is not None else _default_device())
    for _, m in named:
        if isinstance(m, nn.Module):
            m.to(dev).eval()

    readers: list[StereoBenchmark] = []
    for d in datasets:
        if isinstance(d, StereoBenchmark):
            readers.append(d)
        else:
            check_choice("datasets", d, tuple(DATASETS))
            opts = dict((dataset_options or {}).get(d, {}))
            readers.append(get_dataset(d, (roots or {}).get(d), region=region, **opts))

    names = [r.name for r in readers]
    if len(set(names)) != len(names):
        raise ValueError(f"datasets: expected each data set once, got {names}")
    results: list[DatasetResult] = []
    per_reader: list[list[DatasetResult]] = []
    for reader in readers:
        per_reader.append(
            _evaluate_reader(
                named,
                reader,
                estimator=estimator,
                max_disp=max_disp,
                pad_to=pad_to,
                normalize=normalize,
                average=average,
                precision=precision,
                device=dev,
                limit=limit,
                progress=progress,
            )
        )
    for i in range(len(named)):
        results += [rs[i] for rs in per_reader]
    settings = {
        "estimator": estimator,
        "max_disp": max_disp,
        "pad_to": pad_to,
        "normalize": normalize,
        "average": average,
        "precision": precision,
        "device": str(dev),
        "limit": limit,
        "datasets": {
            r.name: {"root": r.root, "region": r.region, "threshold": r.threshold, "pairs": len(r)}
            for r in readers
        },
    }
    return EvaluationReport(results, settings, decimals)


def _evaluate_reader(
    named: list[tuple[str, ModelLike]],
    reader: StereoBenchmark,
    *,
    estimator: Estimator,
    max_disp: float | None,
    pad_to: int,
    normalize: Normalize,
    average: Average,
    precision: Precision,
    device: torch.device,
    limit: int | None,
    progress: bool,
) -> list[DatasetResult]:
    """One reader, every model: each pair is read once and run through all models."""
    n = len(reader) if limit is None else min(limit, len(reader))
    metrics = [StereoMetrics((reader.threshold,), average=average) for _ in named]
    pixels = [torch.zeros((), dtype=torch.int64, device=device) for _ in named]
    with Progress(n, reader.name, unit="img", enabled=progress) as bar:
        for i in range(n):
            s = reader[i]
            left = image_to_tensor(s.left, normalize)[None].to(device)
            right = image_to_tensor(s.right, normalize)[None].to(device)
            gt = torch.from_numpy(s.disp)[None].to(device)
            region = torch.from_numpy(s.valid)[None].to(device)
            for j, (name, model) in enumerate(named):
                pred, d = predict_disparity(
                    model,
                    left,
                    right,
                    estimator=estimator,
                    pad_to=pad_to,
                    precision=precision,
                    name=name,
                )
                bound = max_disp if max_disp is not None else d
                valid = region & (gt < bound) if bound is not None else region
                metrics[j].update(pred, gt, valid)
                pixels[j] += (valid & torch.isfinite(gt) & (gt > 0)).sum()
            bar.update(1)
    out = []
    key = f"bad_{reader.threshold:g}"
    for (name, _), m, p in zip(named, metrics, pixels, strict=True):
        values = {k: float(v) for k, v in m.compute().items()}
        out.append(
            DatasetResult(
                model=name,
                dataset=reader.name,
                images=n,
                pixels=int(p),
                region=reader.region,
                threshold=reader.threshold,
                epe=values["epe"],
                bad=values[key],
                d1=values["d1"] if reader.reports_d1 else None,
            )
        )
    return out
