"""Optional compiled CPU kernels: numba plumbing shared by the kernels (private).

The vectorized torch code runs everywhere (CPU, CUDA, MPS) and is the reference
implementation. On a CPU, per-pixel work such as Algorithm 1's peak walks is much cheaper as a
compiled loop over each pixel's bins (one pass, no log-step scans, no packed sort keys), so
when `numba <https://numba.pydata.org>`_ is installed (``pip install "midas-loss[fast]"``)
``backend="auto"`` uses it for float32/float64 CPU tensors. Both backends are tested against
the same per-pixel references and against each other.

Kernels are compiled on first use (a few seconds, then cached on disk next to this package)
and run over rows of pixels with numba's ``prange``, on at most ``torch.get_num_threads()``
threads. Fork-safe threading layers are preferred (``tbb``, then ``workqueue``, then ``omp``;
``NUMBA_THREADING_LAYER`` / ``NUMBA_THREADING_LAYER_PRIORITY`` override), and calls are
serialised by a lock, since the ``workqueue`` layer does not allow two parallel kernels at
once.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import Tensor

from ._checks import check_choice

__all__: list[str] = []  # private module

Backend = Literal["auto", "torch", "numba"]
BACKENDS: tuple[str, ...] = ("auto", "torch", "numba")

try:  # pragma: no cover - depends on the environment
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - depends on the environment
    _numba = None
    HAVE_NUMBA = False

if _numba is not None and not any(
    k in os.environ for k in ("NUMBA_THREADING_LAYER", "NUMBA_THREADING_LAYER_PRIORITY")
):
    # Prefer fork-safe threading layers: after a parallel kernel ran on GNU OpenMP, a forked
    # child (a DataLoader worker, multiprocessing) that runs one is killed by numba. The lock in
    # :func:`run` makes the thread-unsafe workqueue layer safe here. Takes effect only if no
    # parallel numba code has run in this process yet; the environment variables override it.
    _numba.config.THREADING_LAYER_PRIORITY = ["tbb", "workqueue", "omp"]

_LOCK = threading.Lock()

#: dtypes the compiled kernels take (half precision goes through the torch code).
KERNEL_DTYPES = (torch.float32, torch.float64)


def njit(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``numba.njit(cache=True, nogil=True, **options)``; without numba, the function as is
    (it is then never called: :func:`use_numba` answers False)."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        if _numba is None:  # pragma: no cover - depends on the environment
            return fn
        return _numba.njit(cache=True, nogil=True, **options)(fn)

    return wrap


#: ``numba.prange`` inside compiled kernels (plain ``range`` without numba).
prange = range if _numba is None else _numba.prange


def use_numba(backend: str, *tensors: Tensor) -> bool:
    """Whether a call with ``backend`` on ``tensors`` runs the compiled kernel.

    ``"auto"``: numba is installed, every tensor is a float32/float64 CPU tensor, and none
    needs gradients (the kernels' outputs carry none; the torch code's do). ``"torch"``: never.
    ``"numba"``: always, or an error saying why it cannot.
    """
    check_choice("backend", backend, BACKENDS)
    if backend == "torch":
        return False
    fits = all(t.device.type == "cpu" and t.dtype in KERNEL_DTYPES for t in tensors)
    if backend == "auto":
        grads = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
        return HAVE_NUMBA and fits and not grads
    if not HAVE_NUMBA:
        raise ValueError(
            'backend: "numba" needs the numba package (pip install "midas-loss[fast]"); '
            'use backend="torch" or "auto"'
        )
    for t in tensors:
        if t.device.type != "cpu" or t.dtype not in KERNEL_DTYPES:
            raise ValueError(
                'backend: "numba" takes float32/float64 CPU tensors, got '
                f"{t.dtype} on {t.device}; use backend=\"torch\" or \"auto\""
            )
    return True


def as_array(t: Tensor) -> Any:
    """A numpy view of a CPU tensor (no copy, strides kept; gradients are not followed)."""
    return t.detach().numpy()


def run(kernel: Callable[..., Any], *args: Any) -> Any:
    """Call a parallel kernel on at most ``torch.get_num_threads()`` threads, one call at a
    time."""
    assert _numba is not None  # guarded by use_numba
    with _LOCK:
        threads = max(1, min(torch.get_num_threads(), _numba.config.NUMBA_NUM_THREADS))
        previous = _numba.get_num_threads()
        _numba.set_num_threads(threads)
        try:
            return kernel(*args)
        finally:
            _numba.set_num_threads(previous)
