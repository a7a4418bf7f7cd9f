"""The options that several ``midas-loss`` subcommands share, defined once, and the one way a
subcommand is added (:class:`Subcommand`).

``--pad-to``, ``--precision``, ``--normalize``, ``--device`` and ``--limit`` (generate,
evaluate), ``--dry-run`` (generate, demo) and ``--no-progress`` (all three) have the same
type, choices and default everywhere; a subcommand may word the help for its own context.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, get_args

from ..io.images import Normalize
from ..offline.inference import PRECISIONS

__all__ = ["SHARED_OPTIONS", "Subcommand", "add_shared_options"]

#: Option name (without ``--``) -> ``add_argument`` keywords, the default help included.
SHARED_OPTIONS: dict[str, dict[str, Any]] = {
    "pad-to": {
        "type": int,
        "default": 32,
        "help": "pad inputs (top, right) to a multiple of this (default 32)",
    },
    "precision": {"choices": PRECISIONS, "default": "fp32"},
    "normalize": {"choices": get_args(Normalize), "default": "imagenet"},
    "device": {"default": None},
    "limit": {"type": int, "default": None, "metavar": "N"},
    "dry-run": {"action": "store_true"},
    "no-progress": {"action": "store_true", "help": "no progress bar"},
}


def add_shared_options(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    *names: str,
    action: type[argparse.Action] | None = None,
    **helps: str | None,
) -> None:
    """Add the shared options ``names`` (in that order) to ``parser`` or an argument group.

    Args:
        parser: The subcommand's parser or one of its argument groups.
        names: Keys of :data:`SHARED_OPTIONS`, e.g. ``"pad-to"``.
        action: The ``argparse.Action`` class of those of them that store a value (``None``:
            argparse's own), for example one that notes which options were given.
        helps: Help texts by option, dashes as underscores (``no_progress=None``: no help);
            an option not named here keeps the help of :data:`SHARED_OPTIONS`, if any.

    Raises:
        ValueError: An unknown option name, or a help for an option not in ``names``.
    """
    for name in names:
        if name not in SHARED_OPTIONS:
            raise ValueError(f"names: expected one of {', '.join(SHARED_OPTIONS)}, got {name!r}")
    extra = set(helps) - {n.replace("-", "_") for n in names}
    if extra:
        raise ValueError(f"helps: expected helps only for {names}, got {sorted(extra)}")
    for name in names:
        kw = dict(SHARED_OPTIONS[name])
        key = name.replace("-", "_")
        if key in helps:
            kw["help"] = helps[key]
        if action is not None and "action" not in kw:
            kw["action"] = action
        parser.add_argument(f"--{name}", **kw)


@dataclasses.dataclass(frozen=True)
class Subcommand:
    """A ``midas-loss`` subcommand, added to the command line one way for all of them.

    Attributes:
        name: The subcommand.
        help: Its line in ``midas-loss --help``.
        description: The text of ``midas-loss NAME --help``.
        add_arguments: Adds its options to its parser.
        run: Runs it from the parsed arguments; returns the exit status.
    """

    name: str
    help: str
    description: str
    add_arguments: Callable[[argparse.ArgumentParser], object]
    run: Callable[[argparse.Namespace], int]

    def add_to(self, subparsers: Any) -> argparse.ArgumentParser:
        """Add the subcommand to the object ``ArgumentParser.add_subparsers`` returned; its
        ``func`` default is :attr:`run` (what :func:`midas_loss.cli.main` calls). Returns its
        parser."""
        parser = subparsers.add_parser(self.name, help=self.help, description=self.description)
        self.add_arguments(parser)
        parser.set_defaults(func=self.run)
        return parser

    def main(self, argv: Sequence[str]) -> int:
        """``midas-loss NAME ARGV`` (``argv``: the arguments after the name) with only this
        subcommand's parser; returns the exit status."""
        parser = argparse.ArgumentParser(prog="midas-loss")
        self.add_to(parser.add_subparsers(dest="command", required=True))
        return self.run(parser.parse_args([self.name, *argv]))
