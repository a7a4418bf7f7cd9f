"""``midas-loss demo``: the command line of the toy mini-pipeline (:mod:`midas_loss.toy`).

Also ``python examples/mini_pipeline.py [options]``. Without a preset option it runs the
default configuration (every stage; smooth-L1 and MIDAS against LaplacianCE over 4 paired
seeds, minutes on a CPU); ``--full`` the larger one, ``--quick`` and ``--smoke`` shorter ones. ``--study`` runs
the same pipeline with the study's configuration (every arm of
:data:`midas_loss.toy.config.STUDY_ARMS` x 5 seeds) and writes the paired statistics against
LaplacianCE (``study.md``); ``--study baselines`` runs the paper's baselines and ensemble grid
(:data:`midas_loss.toy.config.BASELINE_ARMS` x 3 seeds) against MIDAS and LaplacianCE, with
the paper's orderings (Tables 3-5).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from ..toy.config import LABELS, PRESETS, DemoConfig
from ..toy.pipeline import run_pipeline
from .generate import main as generate_main
from .options import Subcommand, add_shared_options

__all__ = ["DEMO", "add_arguments", "config_from_args", "main", "run_from_args"]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the mini-pipeline's options to ``parser`` (``midas-loss demo`` and the example)."""
    d = PRESETS["default"]
    p = parser
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--full",
        action="store_true",
        help="the larger run (600 pairs, 4 methods x 2 seeds, 400 steps; about 4x the default's "
        "time, estimate printed first)",
    )
    g.add_argument("--quick", action="store_true", help="a shorter run (half resolution only)")
    g.add_argument("--smoke", action="store_true", help="a few seconds: checks that it runs (CI)")
    g.add_argument(
        "--study",
        nargs="?",
        const="study",
        choices=("study", "baselines"),
        default=False,
        help="the paired study (<= 90 minutes on 2 idle cores): 6 arms x 5 seeds, "
        "differences to LaplacianCE with 95%% t-intervals in study.md; '--study baselines': "
        "the paper's Tables 3-5 (ADL, KD, Average, Entropy, Confidence, MIDAS ensembles "
        "1x1/1x2/2x1/2x2, LaplacianCE) x 3 seeds against MIDAS and LaplacianCE "
        "(<= 120 minutes on 2 shared cores)",
    )
    p.add_argument("--out", default=None, help=f"output folder (default {d.out!r})")
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="S",
        help=f"student seeds (default {list(d.seeds)}; --study: "
        f"{list(PRESETS['study'].seeds)}; --study baselines: {list(PRESETS['baselines'].seeds)})",
    )
    p.add_argument("--steps", type=int, default=None, help=f"steps per student (default {d.steps})")
    p.add_argument(
        "--member-seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="S",
        help=f"seeds per member architecture (default {list(d.member_seeds)})",
    )
    p.add_argument(
        "--member-steps",
        type=int,
        default=None,
        help=f"steps per ensemble member (default {d.member_steps})",
    )
    p.add_argument("--member-archs", nargs="+", choices=("gwc", "concat"), default=None)
    p.add_argument("--methods", nargs="+", choices=tuple(LABELS), default=None)
    p.add_argument("--train-pairs", type=int, default=None, help=f"default {d.train_pairs}")
    p.add_argument("--batch-size", type=int, default=None, help=f"default {d.batch_size}")
    p.add_argument(
        "--width",
        type=int,
        default=None,
        dest="net_width",
        help=f"feature width of the networks (default {d.net_width})",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes training side by side (default: 2, at most the CPUs; "
        "1 = everything in this process)",
    )
    p.add_argument("--no-full", action="store_true", help="skip the full-resolution evaluation")
    p.add_argument("--no-figures", action="store_true")
    add_shared_options(
        p, "no-progress", "dry-run", no_progress=None, dry_run="print the plan and estimate only"
    )
    return p


def config_from_args(args: argparse.Namespace) -> DemoConfig:
    """The :class:`DemoConfig` that parsed arguments of :func:`add_arguments` describe."""
    preset = "smoke" if args.smoke else "quick" if args.quick else "full" if args.full else "default"
    if args.study:
        preset = args.study
    cfg = PRESETS[preset]
    kw: dict[str, Any] = {}
    for name in (
        "out",
        "steps",
        "member_steps",
        "train_pairs",
        "batch_size",
        "net_width",
        "workers",
    ):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    for name in ("seeds", "member_seeds", "member_archs", "methods"):
        if getattr(args, name) is not None:
            kw[name] = tuple(getattr(args, name))
    if "workers" not in kw:  # the preset's, but never more than the CPUs
        kw["workers"] = max(1, min(cfg.workers, os.cpu_count() or 1))
    if args.no_full:
        kw["full_resolution"] = False
    if args.no_figures:
        kw["figures"] = False
    if args.no_progress:
        kw["progress"] = False
    return replace(cfg, **kw)


def run_from_args(args: argparse.Namespace, argv: Sequence[str] | None = None) -> int:
    """Run the pipeline for parsed arguments; returns the exit status.

    Args:
        args: The parsed arguments.
        argv: The arguments they were parsed from, recorded as the run's command (default:
            this process's ``sys.argv``).
    """
    try:
        cfg = config_from_args(args)
    except (TypeError, ValueError) as e:
        print(f"midas-loss demo: error: {e}", file=sys.stderr)
        return 2
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "midas-loss"
    prog = "python -m midas_loss" if name == "__main__.py" else name
    rest = list(sys.argv[1:] if argv is None else argv)
    # the targets through midas-loss generate's entry point (the toy does not import the cli)
    run_pipeline(cfg, dry_run=args.dry_run, command=shlex.join([prog, *rest]), generate=generate_main)
    return 0


DEMO = Subcommand(
    "demo",
    help="the CPU mini-reproduction (ensemble, targets, students, Motorcycle)",
    description="MIDAS at toy scale on a CPU; see docs/mini_pipeline.md.",
    add_arguments=add_arguments,
    run=run_from_args,
)


def main(argv: Sequence[str] | None = None) -> int:
    """``python examples/mini_pipeline.py [options]``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="mini_pipeline",
        description="MIDAS at toy scale on a CPU: ensemble, targets with "
        "midas-loss generate, students, evaluation on Middlebury Motorcycle.",
    )
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv), argv)
