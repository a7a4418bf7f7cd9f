"""Resuming a generation run: which cache files exist, are intact and match the settings.

A file that exists and reads back with the same settings is kept; a truncated or corrupt one is
reported by name and regenerated; files written with other settings (or without metadata) stop
the run unless ``overwrite``. Temporaries that a killed run left behind are removed.
Internal API of :mod:`midas_loss.offline`.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Any, NamedTuple

from ..io.cache import CacheFileError, verify_target
from .dist import Shards

__all__ = ["Scan", "scan_cache"]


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
    mismatched: list[str] = []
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
        if meta is None or meta.get("settings") != settings:
            old = meta.get("settings") if meta is not None else None
            if isinstance(old, dict):
                keys = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
                mismatched.append(f"{path} (differs in {', '.join(keys)})")
            else:
                mismatched.append(f"{path} (no midas-loss metadata)")
        else:
            skipped += 1
    _remove_stale_temporaries(todo_paths)
    scans = shards.gather((len(todo), skipped, mismatched[:3], len(mismatched)))
    n_mismatch = sum(s[3] for s in scans)
    if n_mismatch:
        first = [p for s in scans for p in s[2]][:3]
        raise ValueError(
            f"out: {n_mismatch} existing cache file(s) were written with other settings or without "
            f"metadata (e.g. {', '.join(first)}); pass overwrite=True (--overwrite) or another out folder"
        )
    return Scan(todo, skipped, regenerated, sum(s[0] for s in scans))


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
