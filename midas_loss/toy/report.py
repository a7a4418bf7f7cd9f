"""The mini-pipeline's report: Markdown tables, disparity and error figures, JSON output."""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .config import LABELS, THRESHOLDS

__all__ = [
    "Figures",
    "figures",
    "format_summary",
    "format_tables",
    "jsonable",
    "summarize",
    "write_figures",
    "write_text",
]

_ESTIMATORS = {"dme": "DME", "soft_argmin": "soft-argmin"}


def _agg(values: list[float]) -> tuple[float, float]:
    """Mean and half-range ((max - min) / 2) over seeds."""
    a = np.asarray(values, dtype=np.float64)
    return float(a.mean()), float((a.max() - a.min()) / 2) if len(a) > 1 else 0.0


def format_tables(results: dict[str, Any]) -> str:
    """Markdown tables of a :func:`~midas_loss.toy.pipeline.run_pipeline` result, one per evaluation resolution.

    Args:
        results: The result (or the ``results.json`` it wrote).

    Returns:
        The tables; cells are ``mean ± half-range over seeds`` (EPE in px, rates in %).
    """
    lines: list[str] = []
    keys = ["epe"] + [f"bad_{t:g}" for t in THRESHOLDS]
    heads = ["EPE", ">1px", ">2px", ">3px"]
    groups: list[tuple[str, list[dict[str, Any]]]] = []
    by_method: dict[str, list[dict[str, Any]]] = {}
    for s in results["students"]:
        by_method.setdefault(s["method"], []).append(s)
    for m, runs in by_method.items():
        groups.append((f"{LABELS[m]} (n={len(runs)})", runs))
    for mem in results["members"]:
        groups.append((f"member {mem['name']} (LaplacianCE)", [mem]))
    for name, row in results["constants"].items():
        groups.append((name, [{"scores": row}]))
    for res, bins in results["resolutions"].items():
        pair_shape = results["evaluation_sizes"][res]
        lines.append(f"Motorcycle, {res} resolution ({pair_shape[0]}x{pair_shape[1]}, D = {bins}):")
        lines.append("")
        lines.append(
            "| method | "
            + " | ".join(f"{e} {h}" for e in ("soft-argmin", "DME") for h in heads)
            + " |"
        )
        lines.append("|---|" + "---:|" * 8)
        for label, runs in groups:
            cells = []
            for est in ("soft_argmin", "dme"):
                for k in keys:
                    mean, spread = _agg([r["scores"][res][est][k] for r in runs])
                    cells.append(f"{mean:.2f}" + (f" ± {spread:.2f}" if len(runs) > 1 else ""))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


class Figures:
    """Where the pipeline's figures go: ``out/figures/NAME.png`` at 90 dpi, each recorded.

    Attributes:
        plt: ``matplotlib.pyplot`` on the Agg back-end.
        folder: ``out/figures`` (made).
        written: The paths saved so far.
    """

    def __init__(self, plt: Any, out: Path) -> None:
        self.plt, self.folder, self.written = plt, out / "figures", []
        self.folder.mkdir(parents=True, exist_ok=True)

    def save(self, fig: Any, name: str) -> None:
        """Save ``fig`` as ``NAME.png``, close it and record its path."""
        path = self.folder / f"{name}.png"
        fig.savefig(path, dpi=90)
        self.plt.close(fig)
        self.written.append(str(path))


def figures(out: Path, log: Callable[[str], None], what: str) -> Figures | None:
    """The :class:`Figures` of a figure writer of the pipeline.

    Args:
        out: The output folder (figures go to ``out/figures``).
        log: Where a note goes when matplotlib is missing.
        what: What the note says is not written.

    Returns:
        The figures, or ``None`` when matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log(f"matplotlib is not installed: no {what} (pip install 'midas-loss[plot]')")
        return None
    return Figures(plt, out)


def write_figures(
    results: dict[str, Any],
    maps: dict[str, dict[str, np.ndarray]],
    out: Path,
    log: Callable[[str], None],
) -> list[str]:
    """Disparity and error maps of the members and the first seed's students on Motorcycle,
    ``motorcycle_<resolution>_<estimator>.png``.

    Args:
        results: The pipeline's result (members, students, scores, resolutions).
        maps: Run name -> ``"<resolution>/<estimator>"`` -> predicted disparity.
        out, log: As in :func:`figures`.

    Returns:
        :attr:`Figures.written` (empty without matplotlib).
    """
    figs = figures(out, log, "figures")
    if figs is None:
        return []
    from .motorcycle import load_motorcycle

    plt = figs.plt
    first_seed = results["config"]["seeds"][0]
    rows = [(f"member {m['name']}", m["name"]) for m in results["members"]]
    rows += [
        (f"{LABELS[s['method']]} (seed {s['seed']})", s["name"])
        for s in results["students"]
        if s["seed"] == first_seed
    ]
    disp_cmap = plt.get_cmap("turbo").with_extremes(bad="0.6")
    err_cmap = plt.get_cmap("magma").with_extremes(bad="0.6")
    for res in results["resolutions"]:
        pair = load_motorcycle(res)  # type: ignore[arg-type]
        gt = pair.disparity.numpy()
        ok = np.isfinite(gt)
        vmax = float(np.nanmax(np.where(ok, gt, np.nan)))
        for est in ("dme", "soft_argmin"):
            n = len(rows) + 1
            aspect = gt.shape[1] / gt.shape[0]
            fig, axes = plt.subplots(
                n,
                2,
                figsize=(2 * 2.4 * aspect + 1.0, 2.4 * n + 0.4),
                squeeze=False,
                layout="constrained",
            )
            axes[0, 0].imshow(pair.left.permute(1, 2, 0).numpy())
            axes[0, 0].set_title("left image", fontsize=9)
            axes[0, 1].imshow(np.where(ok, gt, np.nan), cmap=disp_cmap, vmin=0, vmax=vmax)
            axes[0, 1].set_title("ground truth (grey: none)", fontsize=9)
            for r, (label, name) in enumerate(rows, start=1):
                pred = maps[name][f"{res}/{est}"].astype(np.float32)
                err = np.where(ok, np.abs(pred - np.where(ok, gt, 0)), np.nan)
                score = results["scores_by_name"][name][res][est]
                axes[r, 0].imshow(pred, cmap="turbo", vmin=0, vmax=vmax)
                axes[r, 0].set_title(f"{label}", fontsize=8)
                im = axes[r, 1].imshow(err, cmap=err_cmap, vmin=0, vmax=5)
                axes[r, 1].set_title(
                    f"|error| (0-5 px, grey: no ground truth): EPE {score['epe']:.2f}, "
                    f">2px {score['bad_2']:.1f} %",
                    fontsize=8,
                )
            for ax in axes.flat:
                ax.set_xticks([])
                ax.set_yticks([])
            fig.colorbar(im, ax=axes[1:, 1].tolist(), shrink=0.4, label="|error| px", aspect=30)
            fig.suptitle(
                f"Motorcycle, {res} resolution, {'DME' if est == 'dme' else 'soft-argmin'}",
                fontsize=10,
            )
            figs.save(fig, f"motorcycle_{res}_{est}")
    return figs.written


def jsonable(x: Any) -> Any:
    """``x`` with string keys, lists for tuples and ``None`` for non-finite floats (JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a temporary file in its folder, then a rename)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def summarize(
    students: Sequence[dict[str, Any]],
    resolutions: Sequence[str],
    baseline: str = "laplacian_ce",
    metric: str = "epe",
) -> dict[str, Any] | None:
    """Whether each method differs from ``baseline`` by more than the noise of the paired seeds.

    For every other method (MIDAS first), resolution and estimator: the paired difference
    ``method - baseline`` of ``metric`` over the seeds both trained and its 95 % paired
    t-interval (:func:`midas_loss.toy.stats.paired_difference`); a difference is larger than
    its noise where its interval excludes 0. Nothing is corrected for the number of intervals
    (the summary gives the count expected by chance).

    Args:
        students: The pipeline's student records (``method``, ``seed``, ``scores``).
        resolutions: The evaluation resolutions.
        baseline: The method the others are compared with.
        metric: The metric (``"epe"``, ``"bad_1"``, ...).

    Returns:
        ``{"baseline", "metric", "seeds", "arms", "expected_by_chance"}``, ``arms`` mapping each
        method to ``{"rows", "decided", "larger_than_noise"}`` (``rows``: one per resolution and
        estimator, with the difference's ``mean``, ``low``, ``high``, ``better``, ``n``,
        ``excludes_zero``); ``None`` without the baseline and another method on 2 shared seeds.
    """
    from .stats import paired_difference

    runs: dict[str, dict[int, Any]] = {}
    for s in students:
        runs.setdefault(s["method"], {})[int(s["seed"])] = s["scores"]
    if baseline not in runs:
        return None
    others = sorted((m for m in runs if m != baseline), key=lambda m: (m != "midas", list(runs).index(m)))
    seeds = sorted(set(runs[baseline]).intersection(*(runs[m] for m in others)))
    if not others or len(seeds) < 2:
        return None
    arms: dict[str, Any] = {}
    for arm in others:
        rows = []
        for res in resolutions:
            for est in _ESTIMATORS:
                a = [runs[arm][i][res][est][metric] for i in seeds]
                b = [runs[baseline][i][res][est][metric] for i in seeds]
                d = paired_difference(a, b)
                rows.append(
                    {"resolution": res, "estimator": est, "mean": d.mean, "low": d.low,
                     "high": d.high, "better": d.better, "n": d.n, "excludes_zero": d.excludes_zero}
                )
        decided = [f"{r['resolution']}/{r['estimator']}" for r in rows if r["excludes_zero"]]
        arms[arm] = {"rows": rows, "decided": decided, "larger_than_noise": bool(decided)}
    return {
        "baseline": baseline,
        "metric": metric,
        "seeds": seeds,
        "arms": arms,
        "expected_by_chance": 0.05 * len(resolutions) * len(_ESTIMATORS),
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The lines of :func:`summarize`'s result that the pipeline prints and ``table.md`` ends
    with: one interval per method, resolution and estimator, then each method's answer, yes
    or no."""
    base = LABELS[summary["baseline"]]
    unit = "px" if summary["metric"] == "epe" else "pp"
    n = len(summary["seeds"])
    lines = [
        f"Summary: each method - {base}, {summary['metric'].upper()} in {unit}, paired over seeds "
        f"{summary['seeds']} (mean [95 % paired t-interval], seeds where the method is better):",
        "",
    ]
    answers = []
    for m, arm in summary["arms"].items():
        for r in arm["rows"]:
            verdict = "within the noise"
            if r["excludes_zero"]:
                verdict = f"larger than the noise: {LABELS[m] if r['mean'] < 0 else base} better"
            lines.append(
                f"- {LABELS[m]}, {r['resolution']} resolution, {_ESTIMATORS[r['estimator']]}: "
                f"{r['mean']:+.2f} [{r['low']:+.2f}, {r['high']:+.2f}] ({r['better']}/{n} "
                f"better), {verdict}"
            )
        k, total = len(arm["decided"]), len(arm["rows"])
        if arm["larger_than_noise"]:
            answers.append(f"{LABELS[m]}: yes, in {k} of {total} intervals ({', '.join(arm['decided'])})")
        else:
            answers.append(f"{LABELS[m]}: no, all {total} intervals include 0")
    lines += ["", f"Is the difference to {base} larger than its noise ({n} paired seeds)?"]
    lines += [f"- {a}" for a in answers]
    lines.append(
        f"(95 % intervals, not corrected for their number: by chance about "
        f"{summary['expected_by_chance']:.1f} of a method's {total} would exclude 0.)"
    )
    return "\n".join(lines)
