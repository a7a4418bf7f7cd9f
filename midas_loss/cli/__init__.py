"""Command line: ``midas-loss <subcommand> ...`` (also ``python -m midas_loss <subcommand> ...``).

Subcommands, one module each:

* ``generate`` (:mod:`.generate`): cache MIDAS targets for a file list. Under torchrun
  (``torchrun --nproc_per_node=N -m midas_loss generate ...``) the file list is sharded over
  the ranks; see :mod:`midas_loss.offline.generate`.
* ``evaluate`` (:mod:`.evaluate`): cross-domain evaluation on KITTI 2015/2012, Middlebury and
  ETH3D (the paper's Table 1).
* ``demo`` (:mod:`.demo`): the CPU mini-reproduction.

Each module describes its subcommand as an :class:`.options.Subcommand` (name, help, options,
run), added here the same way; the options they share are defined once in :mod:`.options`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``midas-loss``; each subcommand's ``func`` default runs it."""
    from .._version import __version__
    from .demo import DEMO
    from .evaluate import EVALUATE
    from .generate import GENERATE

    parser = argparse.ArgumentParser(
        prog="midas-loss",
        description="MIDAS: ground-truth distributions distilled from an ensemble.",
    )
    parser.add_argument("--version", action="version", version=f"midas-loss {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (GENERATE, EVALUATE, DEMO):  # one module each, added the same way
        command.add_to(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``midas-loss`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    return args.func(args)
