"""numba's decorators for the compiled kernel modules (private; importing this imports numba).

Only :mod:`midas_loss.kernels.modes_numba` and :mod:`midas_loss.kernels.cluster_numba` import it, and they
are imported only when :func:`midas_loss.kernels.runtime.use_numba` has chosen a kernel.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .runtime import numba_module

__all__: list[str] = []  # private module

_numba = numba_module()
if _numba is None:  # pragma: no cover - guarded by use_numba
    raise ImportError('the compiled kernels need numba: pip install "midas-loss[fast]"')

#: ``numba.prange`` (must be a module-level name of the kernel modules).
prange = _numba.prange


def njit(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``numba.njit`` with ``cache=True`` (compiled once per installation and signature, then
    loaded from disk) and ``nogil=True``."""
    return _numba.njit(cache=True, nogil=True, **options)
