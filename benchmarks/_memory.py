"""Peak resident memory of one call, for the benchmark scripts (Linux ``/proc``; private)."""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any


def status_mib(field: str) -> float:
    """A ``/proc/self/status`` field (``VmRSS``, ``VmHWM``) in MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def peak_extra_mib(fn: Callable[[], Any]) -> tuple[Any, float]:
    """Run ``fn`` once; return its result and how far the resident size rose above the
    resident size just before the call (``VmHWM`` reset through ``/proc/self/clear_refs``)."""
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    before = status_mib("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current resident size
    out = fn()
    return out, max(status_mib("VmHWM") - before, 0.0)
