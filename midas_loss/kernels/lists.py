"""Numba typed lists built by compiled, disk-cached functions (internal API; needs numba).

``numba.typed.List()`` and its ``append`` called from Python compile numba's list internals
afresh in every process (about a second before the first kernel call). Built by the
functions below instead, they are compiled once per installation and item type and then
loaded from numba's cache like the kernels.

:func:`midas_loss.kernels.runtime.typed_list` imports this module when it first builds a
list, so it takes numba's decorator from numba itself, with the options of
:func:`~midas_loss.kernels.runtime.njit` (``cache=True``, ``nogil=True``), not from
:mod:`.runtime`: that import would close a cycle.
"""

from __future__ import annotations

import numba
from numba.typed import List

__all__ = ["append", "start_list"]


@numba.njit(cache=True, nogil=True)
def start_list(first):  # pragma: no cover - compiled
    """A typed list holding ``first``."""
    out = List()
    out.append(first)
    return out


@numba.njit(cache=True, nogil=True)
def append(out, item):  # pragma: no cover - compiled
    """Append ``item`` to the typed list ``out``."""
    out.append(item)
