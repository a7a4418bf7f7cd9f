"""Numba typed lists built by compiled, disk-cached functions (internal API; needs numba).

``numba.typed.List()`` and its ``append`` called from Python compile numba's list internals
afresh in every process (about a second before the first kernel call). Built by the
functions below instead, they are compiled once per installation and item type and then
loaded from numba's cache like the kernels.
"""

from __future__ import annotations

from numba.typed import List

from .runtime import njit

__all__ = ["append", "start_list"]


@njit()
def start_list(first):  # pragma: no cover - compiled
    """A typed list holding ``first``."""
    out = List()
    out.append(first)
    return out


@njit()
def append(out, item):  # pragma: no cover - compiled
    """Append ``item`` to the typed list ``out``."""
    out.append(item)
