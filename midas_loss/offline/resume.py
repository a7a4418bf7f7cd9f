"""Resuming a generation run: which cache files exist, are intact and match the settings.

A file that exists and reads back with the same settings is kept; a truncated or corrupt one is
reported by name and regenerated; files written with other settings, for another target (their
``settings["target"]``; files without it are MIDAS's, written before other targets could be
cached), by another version of their preset's target algorithm
(:func:`~midas_loss.io.algorithm.algorithm_problem`) or without metadata stop the run unless
``overwrite``. Temporaries that a killed run left behind are removed.
Internal API of :mod:`midas_loss.offline`.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Any, NamedTuple

from ..io.algorithm import ALGORITHM_KEY, algorithm_problem
from ..io.cache import DEFAULT_TARGET, TARGET_KEY, CacheFileError, verify_target
from .dist import Shards

__all__ = ["Scan", "scan_cache"]

_SHOWN = 3


class Scan(NamedTuple):
    """The outcome of :func:`scan_cache` on one rank."""

    todo: list[int]
    skipped: int
    regenerated: list[str]
    todo_all_ranks: int


def scan_cache(
    files: list[tuple[int, str]],
    settings: dict[str, Any],
    shards: Shards,
    *,
    overwrite: bool,
    verify: str,
) -> Scan:
    """Check this rank's cache files and agree over the ranks on what is left to do.

    Args:
        files: ``(sample index, cache path)`` of this rank's samples.
        settings: The settings every kept file must have been written with.
        shards: The ranks (every rank calls this).
        overwrite: Regenerate every file.
        verify: ``"full"`` decodes existing files, ``"quick"`` checks their zip directory.

    Returns:
        The sample indices to generate, files kept, corrupt files found, and the number to
        generate over all ranks.

    Raises:
        ValueError: Files written with other settings on any rank (without ``overwrite``).
    """
    todo: list[int] = []
    todo_paths: list[str] = []
    skipped = 0
    regenerated: list[str] = []
    mismatched: dict[str, list[Any]] = {}  # reason -> [count, first file]
    for i, path in files:
        if overwrite or not os.path.exists(path):
            todo.append(i)
            todo_paths.append(path)
            continue
        try:
            meta = verify_target(path, full=verify == "full")
        except CacheFileError as e:
            print(
                f"[rank {shards.rank}] corrupt cache file, regenerating: {e}",
                file=sys.stderr,
                flush=True,
            )
            regenerated.append(path)
            todo.append(i)
            todo_paths.append(path)
            continue
        why = _mismatch(meta, settings)
        if why is None:
            skipped += 1
        else:
            mismatched.setdefault(why, [0, path])[0] += 1
    _remove_stale_temporaries(todo_paths)
    scans = shards.gather((len(todo), skipped, mismatched))
    reasons: dict[str, list[Any]] = {}
    for s in scans:
        for why, (count, first) in s[2].items():
            reasons.setdefault(why, [0, first])[0] += count
    if reasons:
        n = sum(count for count, _ in reasons.values())
        shown = [f"{count} such as {first}: {why}" for why, (count, first) in sorted(reasons.items())]
        more = f"; ... ({len(shown)} reasons in all)" if len(shown) > _SHOWN else ""
        raise ValueError(
            f"out: {n} existing cache file(s) were written with other settings or without "
            f"metadata ({'; '.join(shown[:_SHOWN])}{more}); pass overwrite=True (--overwrite) "
            "to regenerate them, or another out folder"
        )
    return Scan(todo, skipped, regenerated, sum(s[0] for s in scans))


def _mismatch(meta: dict[str, Any] | None, settings: dict[str, Any]) -> str | None:
    """Why an existing file cannot be kept for a run with ``settings`` (``None``: it can).

    A file made for another target (``settings["target"]``, ``"midas"`` when absent) is
    named as such first; the settings are compared key by key, except the target-algorithm
    version, which :func:`~midas_loss.io.algorithm.algorithm_problem` judges (a file without it
    is version 1, which is current for the official preset but not for the paper preset).

    Args:
        meta: The file's metadata (``None``: none).
        settings: The run's settings (what ``generate_targets`` stores).
    """
    old = meta.get("settings") if meta is not None else None
    if not isinstance(old, dict):
        return "without midas-loss metadata"
    old = {TARGET_KEY: DEFAULT_TARGET, **old}
    new = {TARGET_KEY: DEFAULT_TARGET, **settings}
    if old[TARGET_KEY] != new[TARGET_KEY]:
        return f"made for the {old[TARGET_KEY]!r} target, not {new[TARGET_KEY]!r}"
    keys = sorted(k for k in set(old) | set(new) if k != ALGORITHM_KEY and old.get(k) != new.get(k))
    reasons = [f"differ in {', '.join(keys)}"] if keys else []
    stale = algorithm_problem(meta)
    if stale is not None:
        reasons.append(stale)
    return " and ".join(reasons) or None


def _remove_stale_temporaries(paths: list[str]) -> None:
    """Delete ``.<name>.<random>.tmp`` files that a killed run left next to ``paths``."""
    wanted: dict[str, set[str]] = {}
    for p in paths:
        wanted.setdefault(os.path.dirname(p), set()).add(os.path.basename(p))
    for folder, names in wanted.items():
        try:
            entries = os.listdir(folder)
        except OSError:
            continue
        for e in entries:
            if e.startswith(".") and e.endswith(".tmp") and e[1:-4].rsplit(".", 1)[0] in names:
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(folder, e))
