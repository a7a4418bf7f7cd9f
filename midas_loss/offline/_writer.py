"""Cache files written by one background thread and counted in order: what both generation
loops (:mod:`._loop`, the members' targets, and :mod:`._labels`, targets from the label alone)
do with a finished target. Internal to :mod:`midas_loss.offline`."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from types import TracebackType

from torch import Tensor

from .claims import ClaimBook
from .stages import WriteSettings, write_target
from .summary import GenerationSummary, ImageStats

__all__ = ["BackgroundWriter", "Interval"]

Interval = tuple[float, float]


class BackgroundWriter:
    """Writes cache files on one background thread (a context manager: the thread lives inside
    ``with``) and counts each outcome, in submission order, in the summary: a written file
    (its bytes and statistics) or a failure; either way the image's claim is released.

    Args:
        ws: What writing needs.
        summary: Where the outcomes are counted.
        claims: The run's claims.
        fail: Called with ``(path, error)`` for each failure (after counting it).
        pending: Files written but not yet counted, at most, before :meth:`drain` waits.
    """

    def __init__(
        self,
        ws: WriteSettings,
        summary: GenerationSummary,
        claims: ClaimBook,
        fail: Callable[[str, str], None],
        *,
        pending: int = 2,
    ) -> None:
        self.ws, self.summary, self.claims, self._fail = ws, summary, claims, fail
        self.pending = pending
        #: When each file was being written (for the summary's stage times).
        self.writing: list[Interval] = []
        self._queue: list[tuple[Future[tuple[int, Interval]], str, ImageStats]] = []
        self._thread: ThreadPoolExecutor | None = None

    def __enter__(self) -> BackgroundWriter:
        self._thread = ThreadPoolExecutor(max_workers=1)
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._thread is not None:
            self._thread.shutdown(wait=True)
            self._thread = None

    def submit(self, path: str, stored: Tensor, num_bins: int, source: dict[str, str], stats: ImageStats) -> None:
        """Write ``stored`` to ``path`` in the background (counted by a later :meth:`drain`)."""
        if self._thread is None:
            raise RuntimeError("BackgroundWriter.submit: outside its with block")
        self._queue.append((self._thread.submit(self._write, path, stored, num_bins, source), path, stats))

    def _write(self, path: str, stored: Tensor, num_bins: int, source: dict[str, str]) -> tuple[int, Interval]:
        t0 = time.monotonic()
        n = write_target(path, stored, num_bins, source, self.ws)
        return n, (t0, time.monotonic())

    def written(self, nbytes: int, stats: ImageStats, path: str) -> None:
        """Count a file written elsewhere (a CPU worker's) and release its claim."""
        self.summary.add_written(nbytes, stats)
        self.claims.release(path)

    def failed(self, path: str, err: str) -> None:
        """Count a failed image and release its claim."""
        self.summary.failed.append((path, err))
        self.claims.release(path)
        self._fail(path, err)

    def drain(self, block: bool) -> None:
        """Count the files that are written (all of them, waiting, when ``block``; the oldest,
        waiting, while more than ``pending`` are uncounted)."""
        while self._queue and (block or len(self._queue) > self.pending or self._queue[0][0].done()):
            fut, path, stats = self._queue.pop(0)
            try:
                nbytes, interval = fut.result()
                self.writing.append(interval)
                self.written(nbytes, stats, path)
            except Exception as e:
                self.failed(path, f"{type(e).__name__}: {e}")
