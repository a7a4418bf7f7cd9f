"""The study's report: ``study.md`` and the per-seed figures (internal API of the toy pipeline).

The numbers come from :func:`midas_loss.toy.stats.compare_arms` (the ``"study"`` entry of the
pipeline's result, against the first ``compare_to`` arm, and its ``"comparisons"``, against the
others); every difference is written with its confidence interval and sign count, and the
paper's orderings follow when their arms were trained (:mod:`midas_loss.toy.paper`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .config import LABELS
from .report import figures
from .stats import METRICS

__all__ = ["format_study", "write_study_figures"]

_HEADS = {"epe": "EPE", "bad_1": ">1px", "bad_2": ">2px", "bad_3": ">3px"}
_UNITS = {"epe": "px", "bad_1": "pp", "bad_2": "pp", "bad_3": "pp"}
_ESTIMATORS = {"dme": "DME", "soft_argmin": "soft-argmin"}


def _interval(diff: dict[str, Any]) -> str:
    return (
        f"{diff['mean']:+.2f} [{diff['low']:+.2f}, {diff['high']:+.2f}] "
        f"({diff['better']}/{diff['n']} better)"
    )


def _excludes_zero(diff: dict[str, Any]) -> bool:
    return bool(diff["high"] < 0 or diff["low"] > 0)


def _header(results: dict[str, Any]) -> list[str]:
    cfg, env, st = results["config"], results.get("environment", {}), results["study"]
    secs = results.get("seconds", {})
    est = results.get("estimate_seconds", {})
    n_members = len(cfg["member_archs"]) * len(cfg["member_seeds"])
    lines = ["# MIDAS study at toy scale", ""]
    lines.append(
        f"Command: `{results.get('command') or 'run in-process (run_pipeline)'}`"
    )
    lines.append("")
    lines.append(
        f"Machine: {env.get('platform', '?')}, {env.get('cpu_count', '?')} CPUs, Python "
        f"{env.get('python', '?')}, torch {env.get('torch', '?')}; {cfg['workers']} worker "
        f"process(es) x {cfg['threads']} thread(s)."
    )
    if secs:
        lines.append(
            "Time: "
            + ", ".join(f"{k} {v / 60:.1f} min" for k, v in secs.items())
            + (
                f" (estimate before the start: {est['total'] / 60:.1f} min)"
                if est
                else ""
            )
            + "."
        )
    lines += [
        "",
        f"Configuration: {cfg['train_pairs']} toy pairs {cfg['height']}x{cfg['width']}, "
        f"D = {cfg['num_bins']}; ensemble of {n_members} TinyStereoNet(width {cfg['net_width']}) "
        f"({'/'.join(cfg['member_archs'])} x seeds {cfg['member_seeds']}, {cfg['member_steps']} "
        f"steps, LaplacianCE); students {cfg['student_arch']}, {cfg['steps']} steps, batch "
        f"{cfg['batch_size']}, seeds {st['seeds']}: for a given seed every arm starts from the "
        "same weights and sees the same batches in the same order.",
        "",
        "Cells: mean ± standard deviation over the seeds (EPE in px, >N px in % of the pixels "
        "with ground truth). Differences: arm - "
        f"{LABELS[st['baseline']]} per seed, then their mean and its "
        f"{st['confidence']:.0%} interval [low, high] ({st['interval']}); "
        "'k/n better': in k of the n seeds the arm's value is lower (every metric here is "
        "better when lower). Differences of rates are in percentage points (pp).",
        "",
    ]
    return lines


def _differences(
    st: dict[str, Any], res: str, est: str, hits: list[str]
) -> list[str]:
    """The table of every arm's paired difference to ``st``'s baseline at (``res``, ``est``);
    the differences whose interval excludes 0 are appended to ``hits``."""
    base = st["baseline"]
    by_metric = st["cells"][res][est]
    lines = [
        f"| arm - {LABELS[base]} | " + " | ".join(_HEADS[m] for m in METRICS) + " |",
        "|---|" + "---:|" * len(METRICS),
    ]
    for arm in (a for a in st["arms"] if a != base):
        diffs = [by_metric[m][arm]["difference"] for m in METRICS]
        lines.append(f"| {LABELS[arm]} | " + " | ".join(_interval(d) for d in diffs) + " |")
        for m, d in zip(METRICS, diffs, strict=True):
            if _excludes_zero(d):
                hits.append(
                    f"- {res}, {_ESTIMATORS[est]}, {_HEADS[m]}: {LABELS[arm]} - "
                    f"{LABELS[base]} = {d['mean']:+.2f} {_UNITS[m]}, interval "
                    f"[{d['low']:+.2f}, {d['high']:+.2f}] "
                    f"({'better' if d['high'] < 0 else 'worse'}; lower in "
                    f"{d['better']}/{d['n']} seeds)"
                )
    return lines


def _hits(st: dict[str, Any], hits: list[str]) -> list[str]:
    """The list of the differences to ``st``'s baseline whose interval excludes 0."""
    base = st["baseline"]
    total = (len(st["arms"]) - 1) * len(METRICS) * sum(len(v) for v in st["cells"].values())
    lines = [f"## Differences to {LABELS[base]} whose interval excludes 0", ""]
    lines += hits or [f"- none: every interval against {LABELS[base]} contains 0."]
    return [
        *lines,
        "",
        f"{len(hits)} of {total} intervals exclude 0. With {total} comparisons at "
        f"{st['confidence']:.0%}, about {total * (1 - st['confidence']):.1f} would exclude 0 "
        "by chance if no arm differed from the baseline; the intervals are not corrected for "
        "multiple comparisons, and the metrics (and both resolutions) are strongly correlated. "
        "Everything else is a difference this study cannot tell from zero.",
        "",
    ]


def format_study(results: dict[str, Any]) -> str:
    """``study.md``: the per-arm tables and the paired differences, with their intervals.

    The differences to the first baseline (``results["study"]``) follow each per-arm table;
    those to the further baselines (``results["comparisons"]``) have their own sections; when
    the arms of one of the paper's Tables 3-5 were trained, its orderings follow
    (:func:`~midas_loss.toy.paper.format_orderings`).

    Args:
        results: The pipeline's result with its ``"study"`` entry (or the ``results.json``
            it wrote).

    Returns:
        The Markdown text.
    """
    from .paper import format_orderings

    st = results["study"]
    lines = _header(results)
    hits: list[str] = []
    titles: dict[tuple[str, str], str] = {}
    for res, by_est in st["cells"].items():
        shape = results.get("evaluation_sizes", {}).get(res)
        size = f"{shape[0]}x{shape[1]}, " if shape else ""
        for est, by_metric in by_est.items():
            titles[res, est] = (
                f"Motorcycle, {res} resolution ({size}D = {results['resolutions'][res]}), "
                f"{_ESTIMATORS[est]}"
            )
            lines += [f"## {titles[res, est]}", ""]
            lines.append(
                "| arm (n seeds) | " + " | ".join(_HEADS[m] for m in METRICS) + " |"
            )
            lines.append("|---|" + "---:|" * len(METRICS))
            for arm in st["arms"]:
                n = len(by_metric[METRICS[0]][arm]["values"])
                cells = [
                    f"{by_metric[m][arm]['mean']:.2f} ± {by_metric[m][arm]['std']:.2f}"
                    for m in METRICS
                ]
                lines.append(f"| {LABELS[arm]} (n={n}) | " + " | ".join(cells) + " |")
            lines += ["", *_differences(st, res, est, hits), ""]
    lines += _hits(st, hits)
    for other in results.get("comparisons", {}).values():
        lines += [f"## Against {LABELS[other['baseline']]}", ""]
        more: list[str] = []
        for res, est in titles:
            lines += [f"### {titles[res, est]}", "", *_differences(other, res, est, more), ""]
        lines += ["#" + h if h.startswith("## ") else h for h in _hits(other, more)]
    lines += format_orderings(st)
    return "\n".join(lines)


def write_study_figures(
    results: dict[str, Any], out: Path, log: Callable[[str], None]
) -> list[str]:
    """Per-seed paired differences with their intervals, one figure per resolution,
    ``study_<resolution>.png``.

    Each panel (estimator x metric) shows, per arm, the seeds' ``arm - baseline`` as dots, the
    mean and its confidence interval as a bar, and 0 as a line.

    Args:
        results: The pipeline's result with its ``"study"`` entry.
        out, log: As in :func:`~midas_loss.toy.report.figures`.

    Returns:
        :attr:`~midas_loss.toy.report.Figures.written` (empty without matplotlib).
    """
    figs = figures(out, log, "study figures")
    if figs is None:
        return []
    plt = figs.plt
    st = results["study"]
    base = st["baseline"]
    others = [a for a in st["arms"] if a != base]
    jitter = np.linspace(-0.15, 0.15, len(st["seeds"]))
    for res, by_est in st["cells"].items():
        fig, axes = plt.subplots(
            len(by_est),
            len(METRICS),
            figsize=(3.2 * len(METRICS), 2.9 * len(by_est) + 0.9),
            squeeze=False,
            layout="constrained",
        )
        for r, (est, by_metric) in enumerate(by_est.items()):
            for c, m in enumerate(METRICS):
                ax = axes[r, c]
                base_vals = np.asarray(by_metric[m][base]["values"])
                ax.axhline(0.0, color="0.5", lw=0.8)
                for x, arm in enumerate(others):
                    d = by_metric[m][arm]["difference"]
                    per_seed = np.asarray(by_metric[m][arm]["values"]) - base_vals
                    ax.plot(x + jitter, per_seed, "o", ms=3, color="0.35", alpha=0.7)
                    color = "C3" if _excludes_zero(d) else "C0"
                    ax.errorbar(
                        x + 0.3,
                        d["mean"],
                        yerr=[[d["mean"] - d["low"]], [d["high"] - d["mean"]]],
                        fmt="s",
                        ms=4,
                        color=color,
                        capsize=3,
                    )
                ax.set_xticks(range(len(others)))
                ax.set_xticklabels(
                    [LABELS[a] for a in others], rotation=35, ha="right", fontsize=7
                )
                ax.set_title(
                    f"{_ESTIMATORS[est]} {_HEADS[m]} ({_UNITS[m]})", fontsize=9
                )
                ax.tick_params(axis="y", labelsize=7)
        fig.suptitle(
            f"Motorcycle, {res} resolution: arm - {LABELS[base]} per seed (dots), mean and "
            f"{st['confidence']:.0%} paired t-interval (bars; red: excludes 0); below 0 = better",
            fontsize=9,
        )
        figs.save(fig, f"study_{res}")
    return figs.written
