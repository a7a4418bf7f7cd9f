"""Command line: ``midas-loss <subcommand> ...`` (also ``python -m midas_loss <subcommand> ...``).

Subcommands, one module each:

* ``generate`` (:mod:`.generate`): cache MIDAS targets for a file list. Under torchrun
  (``torchrun --nproc_per_node=N -m midas_loss generate ...``) the file list is sharded over
  the ranks; see :mod:`midas_loss.offline.generate`.
* ``evaluate`` (:mod:`.evaluate`): cross-domain evaluation on KITTI 2015/2012, Middlebury and
  ETH3D (the paper's Table 1).
* ``demo`` (:mod:`.demo`): the CPU mini-reproduction.

The options they share are defined once in :mod:`.options`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``midas-loss``; each subcommand's ``func`` default runs it."""
    from .._version import __version__
    from .demo import add_arguments as add_demo_arguments
    from .demo import run_from_args
    from .evaluate import add_evaluate_parser
    from .generate import add_generate_parser

    parser = argparse.ArgumentParser(
        prog="midas-loss",
        description="MIDAS: ground-truth distributions distilled from an ensemble.",
    )
    parser.add_argument("--version", action="version", version=f"midas-loss {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    add_generate_parser(sub)
    add_evaluate_parser(sub)
    demo = sub.add_parser(
        "demo",
        help="the CPU mini-reproduction (ensemble, targets, students, Motorcycle)",
        description="MIDAS at toy scale on a CPU; see docs/mini_pipeline.md.",
    )
    add_demo_arguments(demo)
    demo.set_defaults(func=run_from_args)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``midas-loss`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    return args.func(args)
