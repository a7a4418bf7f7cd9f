"""Resuming a generation run: which cache files exist, are intact and match the settings.

A file that exists and reads back with the same settings is kept; a truncated or corrupt one is
reported by name and regenerated; files written with other settings, for another target (their
``settings["target"]``; files without it are MIDAS's, written before other targets could be
cached), by another version of their preset's target algorithm
(:func:`~midas_loss.io.algorithm.algorithm_problem`) or without metadata stop the run unless
``overwrite``. What ended runs left behind (claim files, temporaries) is removed, never what a
live run holds (:mod:`.claims`); a live run with other settings on the same folder stops this
one. Internal API of :mod:`midas_loss.offline`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

from ..io.algorithm import ALGORITHM_KEY, algorithm_problem
from ..io.cache import DEFAULT_TARGET, TARGET_KEY, CacheFileError, verify_target
from .claims import ClaimBook, other_settings_error
from .dist import Shards

__all__ = ["Scan", "scan_cache", "written_meanwhile"]

_SHOWN = 3


class Scan(NamedTuple):
    """The outcome of :func:`scan_cache` on one rank."""

    todo: list[int]
    skipped: int
    regenerated: list[str]
    todo_all_ranks: int
    before: dict[str, tuple[int, int, int]]  # todo files that existed: (inode, mtime, size)


def _signature(path: str) -> tuple[int, int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def scan_cache(
    files: list[tuple[int, str]],
    settings: dict[str, Any],
    shards: Shards,
    *,
    overwrite: bool,
    verify: str,
    claims: ClaimBook | None = None,
) -> Scan:
    """Check this rank's cache files and agree over the ranks on what is left to do.

    Args:
        files: ``(sample index, cache path)`` of this rank's samples.
        settings: The settings every kept file must have been written with.
        shards: The ranks (every rank calls this).
        overwrite: Regenerate every file.
        verify: ``"full"`` decodes existing files, ``"quick"`` checks their zip directory.
        claims: This run's claims: what ended runs left next to the files is swept first
            (``None``: a book of its own).

    Returns:
        The sample indices to generate, files kept, corrupt files found, the number to
        generate over all ranks, and the signatures of the files to regenerate.

    Raises:
        ValueError: A live generate process with other settings holds a claim in the folder
            (on any rank), or files written with other settings (without ``overwrite``).
    """
    book = claims if claims is not None else ClaimBook(settings)
    live = book.sweep([p for _, p in files])
    todo: list[int] = []
    before: dict[str, tuple[int, int, int]] = {}
    skipped = 0
    regenerated: list[str] = []
    mismatched: dict[str, list[Any]] = {}  # reason -> [count, first file]
    for i, path in files:
        sig = _signature(path)
        if sig is not None:
            before[path] = sig  # kept only for the files to regenerate (below)
        if overwrite or sig is None:
            todo.append(i)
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
            continue
        del before[path]
        why = _mismatch(meta, settings)
        if why is None:
            skipped += 1
        else:
            mismatched.setdefault(why, [0, path])[0] += 1
    scans = shards.gather((len(todo), skipped, mismatched, live))
    others = sorted({o for s in scans for o in s[3]})
    if others:
        raise other_settings_error(others)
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
    return Scan(todo, skipped, regenerated, sum(s[0] for s in scans), before)


def written_meanwhile(
    settings: dict[str, Any], verify: str, before: dict[str, tuple[int, int, int]]
) -> Callable[[str], bool]:
    """The test a claimed image goes through: was its file written by another process since
    the scan (it exists and is not the file the scan saw), so that it can be kept?

    Args:
        settings: The run's settings.
        verify: How the file is checked (as in :func:`scan_cache`).
        before: The scan's signatures of the files to regenerate (:attr:`Scan.before`).

    Raises:
        ValueError: (from the test) The new file was written with other settings.
    """

    def test(path: str) -> bool:
        sig = _signature(path)
        if sig is None or sig == before.get(path):
            return False
        try:
            meta = verify_target(path, full=verify == "full")
        except CacheFileError:
            return False
        why = _mismatch(meta, settings)
        if why is not None:
            raise ValueError(
                f"out: {path} was written meanwhile by another generate process with other "
                f"settings ({why}); wait for the other runs on this folder to end, or use "
                "another out folder"
            )
        return True

    return test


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
