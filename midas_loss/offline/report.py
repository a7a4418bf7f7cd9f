"""The results of an evaluation: per (model, data set) metrics, mean ranks, the table, JSON.

With several models, :func:`mean_rank` adds the mean-rank column of the paper's Table 1: per
data set the models are ranked by its bad-pixel rate (lower is better), ties share the mean of
the ranks they span (1, 2.5, 2.5, 4), and the ranks are averaged over the data sets. Rates are
compared after rounding to the reported precision (``decimals``, default 2), so that two
entries that print the same tie; a NaN rate (no valid pixel) ranks after every number.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = [
    "DatasetResult",
    "EvaluationReport",
    "format_table",
    "mean_rank",
    "rank_with_ties",
]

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
    keys: list[float] = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise TypeError(f"values[{i}]: expected a real number, got {type(v).__name__} {v!r}")
        x = float(v)
        if math.isinf(x):
            raise ValueError(f"values[{i}]: expected a finite number or NaN, got {x!r}")
        if math.isnan(x):
            keys.append(math.inf)  # after every number; NaNs tie with each other
        else:
            keys.append(round(x, decimals) if decimals is not None else x)
    from scipy.stats import rankdata  # here: importing scipy.stats takes seconds

    return [float(r) for r in rankdata(keys, method="average")]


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
