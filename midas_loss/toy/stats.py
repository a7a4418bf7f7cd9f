"""The study's statistics over seeds (internal API of the toy pipeline).

Every arm is trained once per seed, and for a given seed all arms share the initialisation
and the order of the batches (:mod:`midas_loss.toy.training`), so the arms are compared
*paired by seed*: for each seed ``i`` the difference ``d_i = arm_i - baseline_i`` of a metric,
then

* the mean and the sample standard deviation (``ddof = 1``) of the ``d_i``;
* the 95 % two-sided **paired t-interval** ``mean(d) +- t_{0.975, n-1} * sd(d) / sqrt(n)``,
  with the quantile from ``scipy.stats.t.ppf`` (``n - 1`` degrees of freedom);
* the sign count: in how many seeds the arm is better (every metric here, EPE and the > N px
  rates, is better when lower), worse, or tied.

An interval that excludes 0 is what "the arm differs from the baseline" means in the study's
report; nothing is corrected for the number of comparisons (the report says so).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = [
    "INTERVAL_METHOD",
    "METRICS",
    "PairedDifference",
    "compare_arms",
    "mean_std",
    "paired_difference",
]

#: How the intervals are computed (written into results.json and study.md).
INTERVAL_METHOD = (
    "paired t-interval over seeds: mean(d) +- t(1 - alpha/2, n - 1) * sd(d) / sqrt(n), "
    "d = arm - baseline per seed, quantile from scipy.stats.t"
)

#: The metrics of every (resolution, estimator), all better when lower.
METRICS: tuple[str, ...] = ("epe", "bad_1", "bad_2", "bad_3")


@dataclass(frozen=True)
class PairedDifference:
    """The paired difference ``arm - baseline`` of one metric over seeds.

    Attributes:
        mean: Mean of the per-seed differences.
        std: Their sample standard deviation (``ddof = 1``).
        low: Lower end of the confidence interval.
        high: Upper end of the confidence interval.
        confidence: Its level (0.95).
        n: Number of seeds.
        better: Seeds in which the arm is better (lower) than the baseline.
        worse: Seeds in which it is worse (higher).
        ties: Seeds with equal values.
    """

    mean: float
    std: float
    low: float
    high: float
    confidence: float
    n: int
    better: int
    worse: int
    ties: int

    @property
    def excludes_zero(self) -> bool:
        """Whether the interval lies entirely below or entirely above 0."""
        return self.high < 0 or self.low > 0


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof = 1``; 0 for a single value).

    Args:
        values: At least one number.

    Returns:
        ``(mean, std)``.
    """
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(
            f"values: expected a non-empty sequence of numbers, got {values!r}"
        )
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def paired_difference(
    arm: Sequence[float], baseline: Sequence[float], confidence: float = 0.95
) -> PairedDifference:
    """The paired t-interval of ``arm - baseline`` (see the module docstring).

    Args:
        arm: The arm's values, one per seed.
        baseline: The baseline's values for the same seeds, in the same order.
        confidence: Level of the two-sided interval, in (0, 1).

    Returns:
        The :class:`PairedDifference`.

    Raises:
        ValueError: Fewer than 2 pairs, lengths that differ, a non-finite value or a level
            outside (0, 1).
    """
    from scipy import stats

    a = np.asarray(arm, dtype=np.float64)
    b = np.asarray(baseline, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(
            f"arm, baseline: expected two sequences of one length, got {a.shape} and {b.shape}"
        )
    if a.size < 2:
        raise ValueError(
            f"arm: expected at least 2 seeds for a t-interval, got {a.size}"
        )
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError(
            f"arm, baseline: expected finite values, got {a.tolist()}, {b.tolist()}"
        )
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a level in (0, 1), got {confidence}")
    d = a - b
    n = int(d.size)
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n)
    return PairedDifference(
        mean=mean,
        std=sd,
        low=mean - half,
        high=mean + half,
        confidence=confidence,
        n=n,
        better=int((d < 0).sum()),
        worse=int((d > 0).sum()),
        ties=int((d == 0).sum()),
    )


def compare_arms(
    students: Iterable[dict[str, Any]],
    resolutions: Sequence[str],
    baseline: str = "laplacian_ce",
    confidence: float = 0.95,
) -> dict[str, Any]:
    """Per-arm statistics of every metric, and each arm's paired difference to ``baseline``.

    Args:
        students: The pipeline's student records (``method``, ``seed``, ``scores``:
            resolution -> estimator -> metric -> value).
        resolutions: The evaluation resolutions to summarise (``"half"``, ``"full"``, ...).
        baseline: The method the others are compared with.
        confidence: Level of the intervals.

    Returns:
        ``{"baseline", "confidence", "interval", "seeds", "arms", "metrics", "cells"}`` with
        ``cells[resolution][estimator][metric][arm]`` = ``{"values"`` (per seed, in ``seeds``
        order), ``"mean"``, ``"std"``, ``"difference"`` (:class:`PairedDifference` as a dict,
        ``None`` for the baseline)``}``.

    Raises:
        ValueError: No baseline runs, or an arm trained on other seeds than the baseline.
    """
    by_arm: dict[str, dict[int, dict[str, Any]]] = {}
    for s in students:
        by_arm.setdefault(s["method"], {})[int(s["seed"])] = s["scores"]
    if baseline not in by_arm:
        raise ValueError(
            f"baseline: expected one of the trained methods {list(by_arm)}, got {baseline!r}"
        )
    seeds = sorted(by_arm[baseline])
    for arm, runs in by_arm.items():
        if sorted(runs) != seeds:
            raise ValueError(
                f"students: arm {arm!r} expected the baseline's seeds {seeds}, got {sorted(runs)}"
            )
    cells: dict[str, Any] = {}
    for res in resolutions:
        for est in ("dme", "soft_argmin"):
            for metric in METRICS:
                base = [by_arm[baseline][i][res][est][metric] for i in seeds]
                row = (
                    cells.setdefault(res, {}).setdefault(est, {}).setdefault(metric, {})
                )
                for arm, runs in by_arm.items():
                    values = [runs[i][res][est][metric] for i in seeds]
                    mean, std = mean_std(values)
                    diff = None
                    if arm != baseline:
                        diff = asdict(paired_difference(values, base, confidence))
                    row[arm] = {
                        "values": values,
                        "mean": mean,
                        "std": std,
                        "difference": diff,
                    }
    return {
        "baseline": baseline,
        "confidence": confidence,
        "interval": INTERVAL_METHOD,
        "seeds": seeds,
        "arms": list(by_arm),
        "metrics": list(METRICS),
        "cells": cells,
    }
