"""Progress reporting for the offline jobs and the toy pipeline: the one tqdm wrapper.

tqdm is optional (extras ``cli`` and ``demo``). Without it, a bar either stays silent or, with
``every`` seconds given, prints a ``desc: n/total unit`` line to stderr at most that often.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO, TypeVar

__all__ = ["Progress"]

T = TypeVar("T")


class Progress:
    """A progress bar: tqdm when installed and ``enabled``, else the fallback described above.

    Args:
        total: Number of steps.
        desc: Label.
        unit: Unit of a step.
        enabled: ``False``: report nothing.
        every: Without tqdm, print a line at most every ``every`` seconds (``None``: silent).
        file: Stream of the bar and the lines (default ``sys.stderr``).

    Usable as a context manager; :meth:`close` ends the bar.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        unit: str = "img",
        enabled: bool = True,
        every: float | None = None,
        file: TextIO | None = None,
    ) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, 0
        self.enabled, self.every, self.file = enabled, every, file
        self.bar: Any = None
        self._last = time.perf_counter()
        if enabled:
            try:
                from tqdm.auto import tqdm
            except ImportError:
                pass
            else:
                stream = file if file is not None else sys.stderr
                self.bar = tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=stream)

    def update(self, n: int = 1) -> None:
        """Advance by ``n`` steps."""
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
        elif self.enabled and self.every is not None:
            now = time.perf_counter()
            if now - self._last >= self.every:
                self._last = now
                stream = self.file if self.file is not None else sys.stderr
                print(f"{self.desc}: {self.n}/{self.total} {self.unit}", file=stream, flush=True)

    def close(self) -> None:
        """End the bar (idempotent)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def iterate(self, items: Iterable[T]) -> Iterator[T]:
        """Yield ``items``, advancing one step per item, and close at the end."""
        try:
            for item in items:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
