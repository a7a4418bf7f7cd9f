"""The paper's Tables 3-5 and which of their orderings the toy study reproduces (internal API
of the toy pipeline).

The paper (PSMNet trained on SceneFlow) reports bad-pixel rates on four data sets:
KITTI 2015 (> 3 px), KITTI 2012 (> 3 px), Middlebury (> 2 px) and ETH3D (> 1 px). Its MIDAS
row in Tables 3 and 4 is a 3x3 ensemble; the toy's full ensemble (``"midas"``) is 2x2, so in
Table 5 it stands for the paper's 2x2 row, and in Tables 3 and 4 for the paper's MIDAS.

For every pair of arms of a table the paper orders them (on k of its 4 data sets the first is
better); the toy's paired difference of the same two arms (seed by seed, the study's paired
t-interval) either agrees (the interval excludes 0 in the paper's direction), contradicts it
(excludes 0 the other way) or does not decide (contains 0), for each resolution, estimator
and metric.
"""

from __future__ import annotations

from dataclasses import asdict
from itertools import combinations
from typing import Any, Literal

from .config import LABELS
from .stats import METRICS, paired_difference

__all__ = ["DATASETS", "PAPER_TABLES", "Verdict", "format_orderings", "orderings", "verdict"]

#: The paper's test sets and the bad-pixel threshold of each, in its tables' column order.
DATASETS: tuple[str, ...] = ("KITTI 2015 >3px", "KITTI 2012 >3px", "Middlebury >2px", "ETH3D >1px")

#: The paper's rows (bad-pixel rates in %, :data:`DATASETS` order) for the toy's arms.
PAPER_TABLES: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "Table 3 (ground-truth modelling)": {
        "laplacian_ce": (4.73, 4.64, 9.76, 4.18),
        "adl": (4.78, 4.23, 8.85, 3.44),
        "midas": (4.49, 3.72, 7.95, 3.17),
    },
    "Table 4 (ensemble knowledge distillation)": {
        "kd": (4.67, 4.41, 9.00, 4.02),
        "average": (4.58, 3.96, 8.61, 3.53),
        "entropy": (4.61, 4.10, 8.29, 3.71),
        "confidence": (4.54, 3.78, 7.58, 3.75),
        "midas": (4.49, 3.72, 7.95, 3.17),
    },
    "Table 5 (ensemble size, archs x seeds; 0x0 = LaplacianCE, 2x2 = MIDAS)": {
        "laplacian_ce": (4.73, 4.64, 9.76, 4.18),
        "midas_1x1": (4.67, 4.41, 9.00, 4.02),
        "midas_1x2": (4.57, 3.87, 8.47, 3.34),
        "midas_2x1": (4.64, 3.89, 8.27, 3.64),
        "midas": (4.59, 3.82, 8.01, 3.40),
    },
}

#: The toy's answer to one ordering at one (resolution, estimator, metric).
Verdict = Literal["agrees", "contradicts", "undecided"]

_MARK = {"agrees": "✓", "contradicts": "✗", "undecided": "·"}
_ESTIMATORS = {"dme": "DME", "soft_argmin": "soft-argmin"}


def verdict(low: float, high: float) -> Verdict:
    """The toy's answer to "the paper's better arm is better" from the interval of
    ``better - worse`` (below 0: agrees; above 0: contradicts; else undecided)."""
    if high < 0:
        return "agrees"
    if low > 0:
        return "contradicts"
    return "undecided"


def orderings(st: dict[str, Any]) -> list[dict[str, Any]]:
    """Every ordering of the paper's tables whose two arms the study trained.

    Args:
        st: The study's statistics (:func:`~midas_loss.toy.stats.compare_arms`).

    Returns:
        One record per pair and table: ``table``, ``better`` and ``worse`` (the paper's order:
        ``better`` is lower on more of its data sets, or on average when they split 2-2),
        ``paper_wins`` (on how many of the 4 data sets ``better`` is lower), and ``toy``:
        ``{resolution: {estimator: {metric: {"difference": PairedDifference as a dict of
        better - worse, "verdict": Verdict}}}}``.
    """
    trained = set(st["arms"])
    out = []
    for table, rows in PAPER_TABLES.items():
        arms = [a for a in rows if a in trained]
        for a, b in combinations(arms, 2):
            wins = sum(x < y for x, y in zip(rows[a], rows[b], strict=True))
            losses = sum(x > y for x, y in zip(rows[a], rows[b], strict=True))
            if losses > wins or (losses == wins and sum(rows[b]) < sum(rows[a])):
                a, b, wins = b, a, losses
            toy: dict[str, Any] = {}
            for res, by_est in st["cells"].items():
                for est, by_metric in by_est.items():
                    for m in METRICS:
                        d = paired_difference(
                            by_metric[m][a]["values"], by_metric[m][b]["values"], st["confidence"]
                        )
                        toy.setdefault(res, {}).setdefault(est, {})[m] = {
                            "difference": asdict(d),
                            "verdict": verdict(d.low, d.high),
                        }
            out.append({"table": table, "better": a, "worse": b, "paper_wins": wins, "toy": toy})
    return out


def format_orderings(st: dict[str, Any]) -> list[str]:
    """The Markdown section of :func:`orderings` (empty when no table has two trained arms):
    per ordering, one mark per metric (EPE, > 1, > 2, > 3 px) at each resolution and estimator
    (✓ agrees, ✗ contradicts, · undecided), the counts, and the EPE intervals."""
    rows = orderings(st)
    if not rows:
        return []
    cols = [(res, est) for res, by_est in st["cells"].items() for est in by_est]
    head = " | ".join(f"{res} {_ESTIMATORS[est]}" for res, est in cols)
    lines = [
        "## The paper's orderings at toy scale",
        "",
        "For each pair of arms of the paper's Tables 3-5: the paper's order (the first arm has "
        "fewer bad pixels on k of its 4 data sets, " + ", ".join(DATASETS) + "), and the toy's "
        "paired difference first - second per metric (EPE, >1px, >2px, >3px): ✓ its "
        f"{st['confidence']:.0%} interval lies below 0 (the toy agrees), ✗ above 0 (the toy "
        "contradicts), · it contains 0 (not decided). The paper's MIDAS row in Tables 3 and 4 "
        "is a 3x3 ensemble, the toy's MIDAS a 2x2 one.",
        "",
    ]
    by_table: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_table.setdefault(r["table"], []).append(r)
    for table, pairs in by_table.items():
        lines += [
            f"### {table}",
            "",
            f"| paper: better than (k/4) | {head} | ✓ | ✗ |",
            "|---|" + "---|" * len(cols) + "---:|---:|",
        ]
        for r in pairs:
            marks = [[r["toy"][res][est][m]["verdict"] for m in METRICS] for res, est in cols]
            flat = [v for cell in marks for v in cell]
            lines.append(
                f"| {LABELS[r['better']]} < {LABELS[r['worse']]} ({r['paper_wins']}/4) | "
                + " | ".join("".join(_MARK[v] for v in cell) for cell in marks)
                + f" | {flat.count('agrees')} | {flat.count('contradicts')} |"
            )
        lines += ["", f"EPE, first - second (px), {st['confidence']:.0%} paired interval:", ""]
        lines += [f"| pair | {head} |", "|---|" + "---|" * len(cols)]
        for r in pairs:
            cells = []
            for res, est in cols:
                d = r["toy"][res][est]["epe"]["difference"]
                cells.append(f"{d['mean']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}]")
            lines.append(
                f"| {LABELS[r['better']]} - {LABELS[r['worse']]} | " + " | ".join(cells) + " |"
            )
        lines.append("")
    return lines
