"""Per-image claims: several ``generate`` processes on one ``--out`` share the work.

Internal API of :mod:`midas_loss.offline`. Before a process builds an image's target it claims
the image: it opens (creating it if need be) the claim file ``.<name>.claim`` next to the
cache file and takes an exclusive, non-blocking ``flock`` on it, then writes who it is into it
(:class:`Owner`: pid, host, the run's start time and a digest of the run's settings). The lock
is the claim; the file's content only names the holder. The kernel drops the lock when the
holder's process ends, however it ends (``SIGKILL`` included), so a claim whose process died
is free: the next process that tries it takes it over, atomically, without any test of pid
liveness (and with none of its races: pid reuse, or two processes both judging a claim dead).
A lock held by a live process on any host that shares the file system's locks (NFSv4 does)
keeps everyone else off the image.

Once the image's file is written (atomically, temporary file then rename) or has failed, the
holder deletes the claim file and then closes it, releasing the lock; a process that had
opened the file before the deletion and gets the lock after it sees that the path no longer
names the file it locked and tries again, so a finished image is never claimed twice. Whoever
takes a claim checks whether the image was written in the meantime (:class:`ClaimedSamples`).

Temporaries (``.<name>.<random>.tmp``) are only created by the image's claim holder, so they
are removed only by a process holding the image's claim: a live process's temporary is never
touched (:meth:`ClaimBook.sweep`, and on taking over a dead process's claim).

Where the file system refuses ``flock`` (or ``fcntl`` is missing), claims are disabled with a
message: each run then does its whole share, as before claims existed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import os
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - not on POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = ["ClaimBook", "ClaimedSamples", "Owner", "claim_path", "other_settings_error", "settings_digest"]

#: The suffix of claim files (``.<cache file name>.claim``).
CLAIM_SUFFIX = ".claim"

#: ``flock`` errors that mean "this file system has no locks" (claims are then disabled).
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}

#: How long to wait for a claim's holder to write its name after taking the lock (seconds).
_NAME_WAIT = 0.5


def claim_path(path: str) -> str:
    """The claim file of cache file ``path``: ``.<name>.claim`` in the same folder."""
    folder, name = os.path.split(path)
    return os.path.join(folder, "." + name + CLAIM_SUFFIX)


def settings_digest(settings: dict[str, Any]) -> str:
    """A short digest of a run's settings: two claims with different digests come from runs
    that would write different files."""
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class Owner:
    """The process holding a claim, as its claim file names it.

    Attributes:
        pid: Its process id.
        host: Its host name.
        since: When its run started (seconds since the epoch; 0: unknown).
        run: The digest of its run's settings (:func:`settings_digest`; ``""``: unknown).
    """

    pid: int
    host: str
    since: float
    run: str

    def describe(self) -> str:
        """``"pid 123 on host (running since 2026-01-01 12:00:00 UTC)"``."""
        if self.pid <= 0:
            return "a process that has not named itself yet"
        since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(self.since)) if self.since else "?"
        return f"pid {self.pid} on {self.host} (running since {since})"

    def wait_hint(self) -> str:
        """How to wait for the process (a shell line, to run on its host)."""
        if self.pid <= 0:
            return "wait for the other generate process to finish"
        where = "" if self.host == socket.gethostname() else f" on {self.host}"
        return f"`while kill -0 {self.pid} 2>/dev/null; do sleep 10; done`{where}"


_UNKNOWN = Owner(0, "?", 0.0, "")


def other_settings_error(owners: list[str]) -> ValueError:
    """The refusal of a run that meets live runs with other settings (``owners``: each one's
    description and how to wait for it)."""
    return ValueError(
        "out: another midas-loss generate process is writing this folder with other settings: "
        f"{'; '.join(owners)}; or use another out folder"
    )


def _with_hint(owner: Owner) -> str:
    return f"{owner.describe()}; wait for it ({owner.wait_hint()})"


def _read_owner(fd: int) -> Owner:
    """The owner a claim file names (waits briefly for a holder that has just locked it)."""
    deadline = time.monotonic() + _NAME_WAIT
    while True:
        try:
            raw = os.pread(fd, 4096, 0)
            rec = json.loads(raw.decode("utf-8")) if raw else None
            if isinstance(rec, dict):
                return Owner(int(rec["pid"]), str(rec["host"]), float(rec["since"]), str(rec["run"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass
        if time.monotonic() > deadline:
            return _UNKNOWN
        time.sleep(0.02)


def _same_file(fd: int, path: str) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


class ClaimBook:
    """This process's claims during one run, and what it left to others.

    Args:
        settings: The run's settings (their digest names the run in its claims).
        log: Where the one message goes if the file system has no locks.

    Attributes:
        me: This process as its claims name it.
        enabled: Claims work here (``flock`` is available on the cache's file system).
        elsewhere: Images claimed by, or written meanwhile by, other processes, by who (the
            owner's :meth:`Owner.describe`, or ``"written meanwhile by another process"``).
        owners: The owners met in ``elsewhere``, by their description.
    """

    def __init__(self, settings: dict[str, Any], log: Callable[[str], None] | None = None) -> None:
        self.me = Owner(os.getpid(), socket.gethostname(), time.time(), settings_digest(settings))
        self.enabled = True
        self.elsewhere: Counter[str] = Counter()
        self.owners: dict[str, Owner] = {}
        self._held: dict[str, int] = {}
        self._log = log

    def _lock(self, fd: int) -> bool:
        """Lock ``fd`` without waiting: True if locked, False if another process holds it."""
        try:
            if fcntl is None:
                raise OSError(errno.ENOSYS, "no fcntl module on this platform")
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            return False
        except OSError as e:
            if e.errno not in _NO_LOCKS:
                raise
            self.enabled = False
            if self._log is not None:
                self._log(
                    f"note: the cache's file system refuses file locks (flock: {e.strerror}): "
                    "claims are off, so another generate process on this --out would do the "
                    "same images again"
                )
            return True

    def take(self, path: str) -> tuple[Owner | None, bool]:
        """Claim the image whose cache file is ``path``.

        Returns:
            ``(None, stale)`` when this process now holds the claim (``stale``: the claim file
            named a process that has ended, whose temporaries of the image were removed), or
            ``(owner, False)`` when a live process holds it.
        """
        if not self.enabled:
            return None, False
        cp = claim_path(path)
        os.makedirs(os.path.dirname(os.path.abspath(cp)), exist_ok=True)
        while True:
            fd = os.open(cp, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                if not self._lock(fd):
                    owner = _read_owner(fd)
                    os.close(fd)
                    return owner, False
                if not self.enabled:
                    os.close(fd)
                    with contextlib.suppress(OSError):
                        os.unlink(cp)
                    return None, False
                if not _same_file(fd, cp):  # released (deleted) while we waited: try again
                    os.close(fd)
                    continue
                stale = os.fstat(fd).st_size > 0
                os.ftruncate(fd, 0)
                os.pwrite(fd, json.dumps(dataclasses.asdict(self.me)).encode("utf-8"), 0)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.close(fd)
                raise
            self._held[path] = fd
            if stale:
                _remove_temporaries(path)
            return None, stale

    def release(self, path: str) -> None:
        """Give up the claim of ``path`` (after its file was written, or failed)."""
        fd = self._held.pop(path, None)
        if fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(claim_path(path))  # first, so that a waiting process sees it is gone
        os.close(fd)

    def release_all(self) -> None:
        """Give up every claim still held (at the end of the run, whatever happened)."""
        for path in list(self._held):
            self.release(path)

    def left_to(self, owner: Owner | None) -> None:
        """Count one image left to ``owner`` (``None``: written meanwhile by someone else)."""
        key = owner.describe() if owner is not None else "written meanwhile by another process"
        self.elsewhere[key] += 1
        if owner is not None:
            self.owners[key] = owner

    def sweep(self, paths: list[str]) -> list[Owner]:
        """Remove what ended processes left next to ``paths``: their claim files, and their
        temporaries, each under the image's claim (a live holder's are left alone).

        Returns:
            The live holders met whose runs have other settings than this one, each described
            with how to wait for it (for :func:`other_settings_error`).
        """
        names: dict[str, set[str]] = {}
        for p in paths:
            names.setdefault(os.path.dirname(p), set()).add(os.path.basename(p))
        others: list[str] = []
        for folder, wanted in names.items():
            try:
                entries = os.listdir(folder)
            except OSError:
                continue
            leftovers = {n for n in map(_leftover_of, entries) if n in wanted}
            for name in sorted(leftovers):
                path = os.path.join(folder, name)
                owner, stale = self.take(path)
                if owner is not None:
                    if owner.run and owner.run != self.me.run:
                        others.append(_with_hint(owner))
                    continue
                if not stale:  # a claim file without a name (or claims are off)
                    _remove_temporaries(path)
                self.release(path)
        return others


def _leftover_of(entry: str) -> str | None:
    """The cache file name a claim file or a temporary belongs to (``None``: neither)."""
    if not entry.startswith("."):
        return None
    if entry.endswith(CLAIM_SUFFIX):
        return entry[1 : -len(CLAIM_SUFFIX)]
    if entry.endswith(".tmp"):
        return entry[1:-4].rsplit(".", 1)[0]
    return None


def _remove_temporaries(path: str) -> None:
    """Delete the ``.<name>.<random>.tmp`` files of cache file ``path`` (whose claim is held)."""
    folder, name = os.path.split(path)
    try:
        entries = os.listdir(folder or ".")
    except OSError:
        return
    for e in entries:
        if e.endswith(".tmp") and _leftover_of(e) == name:
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(folder, e))


class ClaimedSamples:
    """The positions of a run's samples this process claims, in order: a ``DataLoader``
    sampler, so that only claimed images are read.

    A sample whose claim a live process holds is left to it; one whose file was written by
    another process since this run's scan (``written_meanwhile``) is released and left too.
    Both are counted in the book (:meth:`ClaimBook.left_to`) and ``skipped`` is called. A
    live claim of a run with other settings stops the iteration (``ValueError``).

    Args:
        book: The run's claims.
        paths: The samples' cache files.
        written_meanwhile: Whether a claimed sample's file was written by another process
            since the scan (and can be kept).
        skipped: Called once per sample left to another process.
    """

    def __init__(
        self,
        book: ClaimBook,
        paths: list[str],
        written_meanwhile: Callable[[str], bool],
        skipped: Callable[[], None],
    ) -> None:
        self.book, self.paths = book, paths
        self.written_meanwhile, self.skipped = written_meanwhile, skipped

    def __iter__(self) -> Iterator[int]:
        for j, path in enumerate(self.paths):
            owner, _ = self.book.take(path)
            if owner is None and self.book.enabled and self.written_meanwhile(path):
                self.book.release(path)
            elif owner is None:
                yield j
                continue
            elif owner.run and owner.run != self.book.me.run:
                raise other_settings_error([_with_hint(owner)])
            self.book.left_to(owner)
            self.skipped()
