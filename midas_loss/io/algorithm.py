"""Which target algorithm built a cache file, and whether it is the one this package runs.

Each preset's target construction has a version (:data:`TARGET_ALGORITHM`), raised whenever a
change of the code changes that preset's targets. ``midas-loss generate`` records it in every
file's settings (``meta["settings"]["target_algorithm"]``). A file whose settings lack it was
written by midas-loss 0.1.0.dev0 or earlier and is version 1.

A file built by another version of its preset's algorithm than this package's counts as made
with other settings: ``midas-loss generate`` stops on it when resuming (``--overwrite``
regenerates it), ``python -m midas_loss.adapters check`` and the patched ``main.py`` refuse it,
and so does the OpenStereo plug-in at start-up. :func:`algorithm_problem` is the one place this
rule is written; :data:`ALGORITHM_CHANGES` says what each version fixed.

Files of the official preset without the field are current: its algorithm is still version 1
(it never used the prefix sums that version 2 of the paper preset fixed). Files without
metadata (the authors' release), without settings, or of a preset that has no version are not
judged here (the callers report those on their own).

Internal API (used by :mod:`midas_loss.offline`, :mod:`midas_loss.adapters` and
:mod:`midas_loss.openstereo`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .._version import __version__

__all__ = [
    "ALGORITHM_CHANGES",
    "ALGORITHM_KEY",
    "TARGET_ALGORITHM",
    "algorithm_problem",
    "current_algorithm",
]

#: The key of the version in a cache file's ``settings``.
ALGORITHM_KEY = "target_algorithm"

#: This package's target-algorithm version of each preset.
TARGET_ALGORITHM: dict[str, int] = {"paper": 2, "official": 1}

#: ``(preset, version)`` -> what that version changed, i.e. why the files of the versions before
#: it differ.
ALGORITHM_CHANGES: dict[tuple[str, int], str] = {
    ("paper", 2): (
        "midas-loss 0.1.0.dev1 fixed the paper preset's one-bin modes, whose w, mu, b came out "
        "1e-13..1e-12 off their bins so that DBSCAN joined or split chains by rounding: about 5% "
        "of the pixels of noisy ensembles can differ"
    ),
}


def current_algorithm(preset: object) -> int | None:
    """This package's target-algorithm version of ``preset`` (``None``: not a preset with one)."""
    return TARGET_ALGORITHM.get(preset) if isinstance(preset, str) else None


def algorithm_problem(meta: Mapping[str, Any] | None) -> str | None:
    """Why a cache file's targets were not built by this package's algorithm for its preset.

    Args:
        meta: The file's metadata (:func:`~midas_loss.io.read_metadata`; ``None`` for a file
            without it).

    Returns:
        The reason, worded to follow "the file was" (for example "written by midas-loss
        0.1.0.dev0 with target algorithm 1 of the paper preset, before midas-loss 0.1.0.dev1
        fixed the paper preset's one-bin modes, ...: about 5% of the pixels of noisy ensembles
        can differ"; each caller adds its remedy, ``midas-loss generate --overwrite``), or
        ``None`` when the algorithm is the current one or cannot be told (no metadata, no
        settings, or a preset without a version).
    """
    settings = meta.get("settings") if isinstance(meta, Mapping) else None
    if not isinstance(settings, Mapping):
        return None
    preset = settings.get("preset")
    want = current_algorithm(preset)
    if want is None:
        return None
    got = settings.get(ALGORITHM_KEY, 1)  # absent: written before versions were recorded
    if type(got) is int and got == want:
        return None
    package = meta.get("package_version") if isinstance(meta, Mapping) else None
    by = f"midas-loss {package}" if isinstance(package, str) else "midas-loss"
    what = f"target algorithm {got!r} of the {preset} preset"
    if type(got) is not int or got < 1:
        return f"written by {by} with an unknown {what} (expected 1 to {want})"
    if got > want:
        return f"written by {by} with {what}, newer than the {want} that midas-loss {__version__} builds"
    fixes = "; ".join(
        ALGORITHM_CHANGES.get((preset, v), f"version {v} changed the {preset} preset's targets")
        for v in range(got + 1, want + 1)
    )
    return f"written by {by} with {what}, before {fixes}"
