"""Cross-domain evaluation: the protocol of the paper's Table 1, a runner, tables and JSON.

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
``pad_to`` (:func:`midas_loss.offline.generate.pad_to_multiple`, as the upstream test loaders do), the
model's volume (B, D, H', W') is cropped back to the image (the top rows and the right columns
removed), the estimator (``dme`` | ``soft_argmin`` | ``argmax``) gives the disparity, and
:class:`midas_loss.metrics.StereoMetrics` accumulates EPE, the bad-pixel rate and D1. With
``average="images"`` (default, the authors' evaluator) every image weighs the same; with
``"pixels"`` every pixel does.

With several models, :func:`mean_rank` adds the mean-rank column of Table 1: per data set the
models are ranked by its bad-pixel rate (lower is better), ties share the mean of the ranks they
span (1, 2.5, 2.5, 4), and the ranks are averaged over the data sets. Rates are compared after
rounding to the reported precision (``decimals``, default 2), so that two entries that print the
same tie; a NaN rate (no valid pixel) ranks after every number.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import numbers
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from ..core.checks import check_choice, check_number, check_optional_int
from ..datasets import DATASETS, REGIONS, Region, StereoBenchmark, get_dataset
from ..estimators import argmax_disparity, dme, soft_argmin
from .generate import load_ensemble, pad_to_multiple
from ..io.images import Normalize, image_to_tensor
from ..metrics import StereoMetrics

__all__ = [
    "ESTIMATORS",
    "PROTOCOL",
    "DatasetResult",
    "Estimator",
    "EvaluationReport",
    "add_evaluate_parser",
    "evaluate",
    "format_table",
    "load_models",
    "mean_rank",
    "predict_disparity",
    "rank_with_ties",
    "run_evaluate",
]

Estimator = Literal["dme", "soft_argmin", "argmax"]
Average = Literal["images", "pixels"]
Precision = Literal["fp32", "bf16", "fp16"]

#: Estimator name -> function (B, D, H, W) -> (B, H, W).
ESTIMATORS: dict[str, Callable[..., Tensor]] = {
    "dme": dme,
    "soft_argmin": soft_argmin,
    "argmax": argmax_disparity,
}

#: Data set -> (bad-pixel threshold in px, default region, reports D1): the paper's protocol.
PROTOCOL: dict[str, tuple[float, str, bool]] = {
    name: (cls.threshold, cls.default_region, cls.reports_d1) for name, cls in DATASETS.items()
}

_TITLES = {
    "kitti2015": "KITTI 2015",
    "kitti2012": "KITTI 2012",
    "middlebury": "Middlebury",
    "eth3d": "ETH3D",
}


# --------------------------------------------------------------------------- results


@dataclasses.dataclass(frozen=True)
class DatasetResult:
    """The metrics of one model on one data set.

    Attributes:
        model: The model's name.
        dataset: The data set's registry name.
        images: Pairs evaluated.
        pixels: Valid pixels evaluated, over all pairs.
        region: ``"occ"`` or ``"noc"``.
        threshold: Bad-pixel threshold in pixels.
        epe: End-point error in pixels (NaN without valid pixels).
        bad: Percentage of valid pixels with error > ``threshold``.
        d1: KITTI's D1 in percent, for the data sets that report it, else ``None``.
    """

    model: str
    dataset: str
    images: int
    pixels: int
    region: str
    threshold: float
    epe: float
    bad: float
    d1: float | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (NaN becomes ``None``)."""
        return {k: _json_number(v) for k, v in dataclasses.asdict(self).items()}


def _json_number(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@dataclasses.dataclass
class EvaluationReport:
    """All results of an evaluation run.

    Attributes:
        results: One :class:`DatasetResult` per (model, data set), models outer.
        settings: The run's settings (estimator, padding, ...), for the JSON output.
        decimals: Precision of the table and of the rank comparison.
    """

    results: list[DatasetResult]
    settings: dict[str, Any]
    decimals: int = 2

    @property
    def models(self) -> list[str]:
        """Model names in order of first appearance."""
        return list(dict.fromkeys(r.model for r in self.results))

    @property
    def datasets(self) -> list[str]:
        """Data set names in order of first appearance."""
        return list(dict.fromkeys(r.dataset for r in self.results))

    def result(self, model: str, dataset: str) -> DatasetResult:
        """The result of ``model`` on ``dataset``."""
        for r in self.results:
            if r.model == model and r.dataset == dataset:
                return r
        raise KeyError(f"no result for model {model!r} on data set {dataset!r}")

    def mean_ranks(self) -> dict[str, float] | None:
        """The mean rank per model (see :func:`mean_rank`); ``None`` for a single model."""
        if len(self.models) < 2:
            return None
        scores = {m: {d: self.result(m, d).bad for d in self.datasets} for m in self.models}
        return mean_rank(scores, decimals=self.decimals)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict: ``settings``, ``results`` (a list) and ``mean_rank``."""
        ranks = self.mean_ranks()
        return {
            "settings": self.settings,
            "results": [r.to_dict() for r in self.results],
            "mean_rank": ranks,
        }

    def format(self) -> str:
        """The table, see :func:`format_table`."""
        return format_table(self)


# --------------------------------------------------------------------------- ranks


def rank_with_ties(values: Sequence[float], *, decimals: int | None = 2) -> list[float]:
    """Ranks (1 = lowest value) where ties share the mean of the ranks they span.

    Values are rounded to ``decimals`` first (``None``: compared exactly); NaN ranks after
    every number, and NaNs tie with each other.

    Args:
        values: One value per entry, lower is better.
        decimals: Rounding before comparison, or ``None``.

    Returns:
        One rank per entry, e.g. ``[1.0, 2.5, 2.5, 4.0]`` for ``[0.1, 0.3, 0.3, 0.9]``.
    """
    keys = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise TypeError(f"values[{i}]: expected a real number, got {type(v).__name__} {v!r}")
        x = float(v)
        if math.isinf(x):
            raise ValueError(f"values[{i}]: expected a finite number or NaN, got {x!r}")
        if math.isnan(x):
            keys.append((1, 0.0))
        else:
            keys.append((0, round(x, decimals) if decimals is not None else x))
    order = sorted(range(len(keys)), key=lambda i: keys[i])
    ranks = [0.0] * len(keys)
    start = 0
    while start < len(order):
        end = start
        while end + 1 < len(order) and keys[order[end + 1]] == keys[order[start]]:
            end += 1
        shared = (start + end) / 2 + 1  # mean of ranks start+1 .. end+1
        for j in range(start, end + 1):
            ranks[order[j]] = shared
        start = end + 1
    return ranks


def mean_rank(
    scores: Mapping[str, Mapping[str, float]], *, decimals: int | None = 2
) -> dict[str, float]:
    """The mean-rank column of the paper's Table 1.

    Per data set the models are ranked by their score (the data set's bad-pixel rate, lower
    is better) with :func:`rank_with_ties`; each model's ranks are averaged over the data sets.

    Args:
        scores: ``scores[model][dataset]``; every model must have the same data sets.
        decimals: Rounding of the scores before comparison, or ``None`` for exact.

    Returns:
        ``{model: mean rank}``, in the order of ``scores``.
    """
    models = list(scores)
    if not models:
        raise ValueError("scores: expected at least one model, got none")
    datasets = list(scores[models[0]])
    for m in models[1:]:
        if set(scores[m]) != set(datasets):
            raise ValueError(
                f"scores: expected every model to have the data sets {sorted(datasets)}, "
                f"model {m!r} has {sorted(scores[m])}"
            )
    if not datasets:
        raise ValueError("scores: expected at least one data set per model, got none")
    totals = dict.fromkeys(models, 0.0)
    for d in datasets:
        ranks = rank_with_ties([scores[m][d] for m in models], decimals=decimals)
        for m, r in zip(models, ranks, strict=True):
            totals[m] += r
    return {m: totals[m] / len(datasets) for m in models}


# --------------------------------------------------------------------------- table


def _fmt(v: float | None, decimals: int) -> str:
    if v is None:
        return "-"
    if math.isnan(v):
        return "nan"
    return f"{v:.{decimals}f}"


def format_table(report: EvaluationReport) -> str:
    """A Markdown table: one row per model; per data set EPE, the bad-pixel rate (``>Tpx``)
    and D1 for KITTI; the mean rank when there are several models.

    Args:
        report: The results.

    Returns:
        The table, lines joined by newlines.
    """
    dec = report.decimals
    header = ["model"]
    for d in report.datasets:
        r0 = report.result(report.models[0], d)
        title = _TITLES.get(d, d)
        header += [f"{title} EPE", f"{title} >{r0.threshold:g}px"]
        if r0.d1 is not None:
            header.append(f"{title} D1")
    ranks = report.mean_ranks()
    if ranks is not None:
        header.append("mean rank")
    rows = []
    for m in report.models:
        row = [m]
        for d in report.datasets:
            r = report.result(m, d)
            row += [_fmt(r.epe, dec), _fmt(r.bad, dec)]
            if r.d1 is not None:
                row.append(_fmt(r.d1, dec))
        if ranks is not None:
            row.append(f"{ranks[m]:.2f}")
        rows.append(row)
    widths = [max(len(x) for x in col) for col in zip(header, *rows, strict=True)]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    out = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(r) for r in rows]
    return "\n".join(out)


# --------------------------------------------------------------------------- inference


def _output_tensor(output: Any, name: str) -> Tensor:
    if isinstance(output, (list, tuple)):
        if not output:
            raise ValueError(f"model {name!r}: returned an empty sequence")
        output = output[-1]
    if not isinstance(output, Tensor) or output.dim() not in (3, 4):
        got = tuple(output.shape) if isinstance(output, Tensor) else type(output).__name__
        raise ValueError(
            f"model {name!r}: expected a probability volume (B, D, H, W) or a disparity "
            f"(B, H, W), got {got}"
        )
    return output


def predict_disparity(
    model: Callable[[Tensor, Tensor], Any],
    left: Tensor,
    right: Tensor,
    *,
    estimator: Estimator = "dme",
    pad_to: int = 32,
    precision: Precision = "fp32",
    name: str = "model",
) -> tuple[Tensor, int | None]:
    """Run a model on a padded pair and estimate the disparity of the unpadded image.

    The pair is zero-padded at the top and on the right to a multiple of ``pad_to``; the model
    returns a probability volume (or a sequence whose last entry is one), which is cropped back
    to the image and reduced by ``estimator``. A model returning a disparity map (B, H', W')
    directly is cropped and used as is (``estimator`` is then not applied).

    Args:
        model: Called as ``model(left, right)`` on the padded pair, under ``torch.no_grad``.
        left: Normalised left images.
        right: Normalised right images.
        estimator: ``"dme"``, ``"soft_argmin"`` or ``"argmax"``.
        pad_to: Padding multiple (1: none).
        precision: Autocast of the model: ``"fp32"`` (none), ``"bf16"`` or ``"fp16"``.
        name: The model's name, for error messages.

    Returns:
        ``(disparity, D)``: the disparity in pixels (float32) and the volume's D (``None`` for a
        model returning a disparity).

    Shape:
        - left, right: (B, 3, H, W)
        - disparity: (B, H, W)
    """
    check_choice("estimator", estimator, tuple(ESTIMATORS))
    check_choice("precision", precision, ("fp32", "bf16", "fp16"))
    h, w = left.shape[-2:]
    lp, top, _ = pad_to_multiple(left, pad_to)
    rp, _, _ = pad_to_multiple(right, pad_to)
    cast = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
    ctx = (
        torch.autocast(left.device.type, dtype=cast)
        if cast is not None
        else contextlib.nullcontext()
    )
    with torch.no_grad(), ctx:
        out = _output_tensor(model(lp, rp), name)
    expected = tuple(lp.shape[-2:])
    if tuple(out.shape[-2:]) != expected or out.shape[0] != left.shape[0]:
        raise ValueError(
            f"model {name!r}: expected an output of batch {left.shape[0]} and spatial size "
            f"{expected} (the input padded to a multiple of {pad_to}), got shape "
            f"{tuple(out.shape)}"
        )
    out = out[..., top : top + h, :w].float()
    if out.dim() == 3:
        return out, None
    return ESTIMATORS[estimator](out, check_values=False), int(out.shape[1])


# --------------------------------------------------------------------------- runner


def _progress(total: int, enabled: bool, desc: str) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="img", dynamic_ncols=True, desc=desc, file=sys.stderr)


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
    check_choice("precision", precision, ("fp32", "bf16", "fp16"))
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
    bar = _progress(n, progress, reader.name)
    try:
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
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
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


# --------------------------------------------------------------------------- models / CLI


def load_models(spec: str) -> list[tuple[str, nn.Module]]:
    """Resolve ``[NAME=]SPEC`` to named models, with generate's spec convention.

    ``SPEC`` is ``path/to/file.py:fn`` or ``package.module:fn`` where ``fn`` returns a list of
    ``nn.Module`` (or is one), as for ``midas-loss generate --ensemble``
    (:func:`midas_loss.offline.generate.load_ensemble`); every entry is evaluated as a separate model
    (e.g. one per checkpoint). Names: ``NAME`` (or ``SPEC``) for a single model, with
    ``[i]`` appended when there are several.

    Args:
        spec: ``[NAME=]SPEC``.

    Returns:
        ``[(name, model), ...]``.
    """
    name = None
    text = spec
    if "=" in spec:
        name, text = spec.split("=", 1)
        if not name:
            raise ValueError(f"model: expected NAME=SPEC with a non-empty NAME, got {spec!r}")
    members = load_ensemble(text)
    base = name or text
    if len(members) == 1:
        return [(base, members[0])]
    return [(f"{base}[{i}]", m) for i, m in enumerate(members)]


def add_evaluate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``evaluate`` subcommand to a ``midas-loss`` subparsers object.

    Args:
        subparsers: The object returned by ``ArgumentParser.add_subparsers``.

    Returns:
        The subcommand's parser (its ``func`` default is :func:`run_evaluate`).
    """
    p = subparsers.add_parser(
        "evaluate",
        help="cross-domain evaluation on KITTI 2015/2012, Middlebury and ETH3D",
        description="Evaluate models on the training sets of the cross-domain benchmarks "
        "(the paper's Table 1): EPE, the data set's bad-pixel rate (KITTI >3px, Middlebury "
        ">2px at half resolution, ETH3D >1px) and D1 for KITTI; a mean-rank column with "
        "several models.",
    )
    p.add_argument(
        "--model",
        action="append",
        required=True,
        dest="models",
        metavar="[NAME=]SPEC",
        help="'path/to/file.py:fn' or 'package.module:fn' returning a list of models "
        "(generate's --ensemble convention); repeatable; every model returned is a row",
    )
    p.add_argument(
        "--dataset",
        action="append",
        dest="datasets",
        choices=(*DATASETS, "all"),
        default=None,
        help="data set to evaluate (repeatable; default all four)",
    )
    roots = p.add_argument_group("data set folders (default: the environment variables)")
    for name, cls in DATASETS.items():
        roots.add_argument(
            f"--{name}-root", default=None, metavar="DIR", help=f"default ${cls.env_var}"
        )
    roots.add_argument(
        "--eth3d-gt-root",
        default=None,
        metavar="DIR",
        help="ETH3D ground-truth scenes, when not next to the images",
    )
    roots.add_argument(
        "--middlebury-resolution",
        choices=("H", "F", "Q"),
        default="H",
        help="MiddEval3 training set to read (default H, the paper's)",
    )
    roots.add_argument(
        "--middlebury-from-full",
        action="store_true",
        help="halve trainingF instead of reading trainingH (see docs)",
    )
    e = p.add_argument_group("protocol")
    e.add_argument(
        "--estimator",
        choices=tuple(ESTIMATORS),
        default="dme",
        help="disparity estimator (default dme)",
    )
    e.add_argument(
        "--max-disp",
        type=float,
        default=None,
        help="exclusive bound on the ground truth (default: the volume's D)",
    )
    e.add_argument(
        "--pad-to",
        type=int,
        default=32,
        help="pad inputs (top, right) to a multiple of this (default 32)",
    )
    e.add_argument(
        "--region",
        choices=REGIONS,
        default=None,
        help="occ or noc for every data set (default: KITTI occ, others noc)",
    )
    e.add_argument(
        "--average",
        choices=("images", "pixels"),
        default="images",
        help="weigh every image (default) or every pixel the same",
    )
    r = p.add_argument_group("run")
    r.add_argument("--normalize", choices=("imagenet", "unit"), default="imagenet")
    r.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default="fp32")
    r.add_argument("--device", default=None, help="default cuda if available, else cpu")
    r.add_argument(
        "--limit",
        type=int,
        default=None,
        metavar="N",
        help="only the first N pairs of each data set",
    )
    r.add_argument("--decimals", type=int, default=2, help="table precision (default 2)")
    r.add_argument(
        "--json", default=None, metavar="FILE", help="also write JSON here ('-': stdout)"
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_evaluate)
    return p


def run_evaluate(args: argparse.Namespace) -> int:
    """Run ``midas-loss evaluate`` from parsed arguments; returns the exit status
    (0 success, 2 bad input)."""
    try:
        named: dict[str, nn.Module] = {}
        for spec in args.models:
            for name, model in load_models(spec):
                if name in named:
                    raise ValueError(f"model: name {name!r} given twice; use NAME=SPEC")
                named[name] = model
        chosen = args.datasets or ["all"]
        datasets = list(DATASETS) if "all" in chosen else list(dict.fromkeys(chosen))
        roots = {n: getattr(args, f"{n}_root") for n in DATASETS if getattr(args, f"{n}_root")}
        options: dict[str, dict[str, Any]] = {
            "middlebury": {
                "resolution": args.middlebury_resolution,
                "half_from_full": args.middlebury_from_full,
            },
            "eth3d": {"gt_root": args.eth3d_gt_root},
        }
        report = evaluate(
            named,
            datasets,
            roots=roots,
            region=args.region,
            dataset_options=options,
            estimator=args.estimator,
            max_disp=args.max_disp,
            pad_to=args.pad_to,
            normalize=args.normalize,
            average=args.average,
            precision=args.precision,
            device=args.device,
            limit=args.limit,
            decimals=args.decimals,
            progress=not args.no_progress,
        )
    except (ValueError, TypeError, OSError) as e:
        print(f"midas-loss evaluate: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(report.to_json(), indent=2)
    if args.json == "-":
        print(text)
    else:
        print(report.format())
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                f.write(text + "\n")
    return 0
