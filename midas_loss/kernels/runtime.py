"""Optional compiled CPU kernels: the numba runtime and decorators (internal API).

The vectorized torch code runs everywhere (CPU, CUDA, MPS) and is the reference
implementation. On a CPU, per-pixel work such as Algorithm 1's peak walks is much cheaper as a
compiled loop over each pixel's bins (one pass, no log-step scans, no packed sort keys), so
when `numba <https://numba.pydata.org>`_ is installed (``pip install "midas-loss[fast]"``)
``backend="auto"`` uses it for float32/float64 CPU tensors. Both backends are tested against
the same per-pixel references and against each other.

Kernels are compiled on first use (then cached on disk next to this package;
:func:`midas_loss.kernels.compile_kernels` compiles them ahead of time). Each kernel is a serial
loop over rows of pixels, ``kernel(first, step, ...)`` handling rows ``first, first + step,
...``; :func:`run` calls it from at most ``torch.get_num_threads()`` Python threads with the
GIL released (``nogil``). numba's own parallel back-end (``prange``) is not used: it compiled
about twice as slowly, and its threading layers are not all fork-safe or reentrant, whereas
plain threads are both.

Importing this module does not import numba (``import midas_loss`` stays light): :func:`njit`
imports it when a kernel module is loaded, which happens only after :func:`use_numba` has
chosen a kernel.
"""

from __future__ import annotations

import importlib.util
import os
import threading
from collections.abc import Callable
from typing import Any, Literal, get_args

import numpy as np
import torch
from torch import Tensor

from ..core.checks import check_choice
from ..core.schedule import SCHEDULE_ENV, device_schedule

__all__ = [
    "BACKENDS",
    "HAVE_NUMBA",
    "KERNEL_DTYPES",
    "Backend",
    "as_array",
    "njit",
    "numba_module",
    "run",
    "scalar",
    "typed_list",
    "use_numba",
]

Backend = Literal["auto", "torch", "numba"]
BACKENDS: tuple[str, ...] = get_args(Backend)

#: Whether numba is installed (found without importing it: ``import midas_loss`` stays light).
HAVE_NUMBA = importlib.util.find_spec("numba") is not None

_LOADED: dict[str, Any] = {}

#: dtypes the compiled kernels take (half precision goes through the torch code).
KERNEL_DTYPES = (torch.float32, torch.float64)


def numba_module() -> Any:
    """numba, imported on first use; ``None`` if it is missing or broken (the
    import error is kept for the message of ``backend="numba"``)."""
    if "module" not in _LOADED:
        try:
            import numba
        except Exception as exc:  # pragma: no cover - depends on the environment
            _LOADED["module"], _LOADED["error"] = None, exc
        else:
            _LOADED["module"] = numba
    return _LOADED["module"]


def use_numba(backend: str, *tensors: Tensor) -> bool:
    """Whether a call with ``backend`` on ``tensors`` runs the compiled kernel.

    Under the accelerator's schedule (any non-CPU tensor, or ``MIDAS_SCHEDULE=device``, see
    :mod:`midas_loss.core.schedule`) ``"auto"`` gives the torch code and ``"numba"`` raises.
    ``"auto"``: numba is installed, every tensor is a float32/float64 CPU tensor, and none
    needs gradients (the kernels' outputs carry none; the torch code's do). ``"torch"``: never.
    ``"numba"``: always, or an error saying why it cannot.
    """
    check_choice("backend", backend, BACKENDS)
    if backend == "torch":
        return False
    if backend == "auto" and any(device_schedule(t.device) for t in tensors):
        return False
    if backend == "numba" and any(t.device.type == "cpu" and device_schedule(t.device) for t in tensors):
        raise ValueError(
            f'backend: "numba" runs on the CPU schedule only, got {SCHEDULE_ENV}='
            f'{os.environ.get(SCHEDULE_ENV, "")!r} (the accelerator\'s); use backend="torch" or "auto"'
        )
    fits = all(t.device.type == "cpu" and t.dtype in KERNEL_DTYPES for t in tensors)
    if backend == "auto":
        grads = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
        return fits and not grads and HAVE_NUMBA and numba_module() is not None
    if not HAVE_NUMBA or numba_module() is None:
        why = f" ({_LOADED['error']!r})" if _LOADED.get("error") is not None else ""
        raise ValueError(
            f'backend: "numba" needs the numba package (pip install "midas-loss[fast]"){why}; '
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


def scalar(value: float, dtype: torch.dtype) -> Any:
    """``value`` as a numpy scalar of a kernel dtype (float32 or float64), so a compiled
    comparison or sum runs in that dtype, as torch does with a tensor and a Python scalar."""
    return np.float32(value) if dtype == torch.float32 else np.float64(value)


def run(kernel: Callable[..., Any], rows: int, *args: Any) -> None:
    """Call the row kernel ``kernel(first, step, *args)`` over ``rows`` rows on
    ``T = min(torch.get_num_threads(), rows)`` threads: thread ``t`` handles rows ``t, t + T,
    ...`` (interleaved, so that costly regions of an image are shared out). The calling thread
    is one of them; the first exception raised in any thread is raised here.

    A row kernel allocates its scratch once, before its loop over rows: buffers of hundreds
    of KiB allocated per row come from fresh pages each time wherever the allocator hands them
    back to the system (glibc does above its mmap threshold).
    """
    threads = max(1, min(torch.get_num_threads(), rows))
    if threads == 1:
        kernel(0, 1, *args)
        return
    errors: list[BaseException] = []

    def work(first: int) -> None:
        try:
            kernel(first, threads, *args)
        except BaseException as exc:  # re-raised in the calling thread
            errors.append(exc)

    pool = [threading.Thread(target=work, args=(t,), daemon=True) for t in range(1, threads)]
    for thread in pool:
        thread.start()
    work(0)
    for thread in pool:
        thread.join()
    if errors:
        raise errors[0]


def _required_numba() -> Any:
    """numba, or ``ImportError`` (the kernel modules are imported only where it is usable)."""
    numba = numba_module()
    if numba is None:  # pragma: no cover - guarded by use_numba
        raise ImportError('the compiled kernels need numba: pip install "midas-loss[fast]"')
    return numba


def njit(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``numba.njit`` with ``cache=True`` (compiled once per installation and signature, then
    loaded from disk) and ``nogil=True``; imports numba.

    Kernels copy arrays element by element, never by slice assignment (``a[i, :] = b[j, :]``):
    that compiles numba's shape-mismatch error message, several seconds in every process
    that compiles a kernel. (:mod:`.lists`, which this module imports, applies the same
    options itself.)
    """
    return _required_numba().njit(cache=True, nogil=True, **options)


def typed_list(arrays: list[np.ndarray]) -> Any:
    """``arrays`` (one dtype, ndim and layout) as a numba typed list.

    Kernels that take a variable number of member volumes receive them this way: one compiled
    signature whatever their number, and no stacked copy.
    """
    from .lists import append, start_list  # imports numba

    if not arrays:
        raise ValueError("arrays: expected at least one array, got none")
    out = start_list(arrays[0])
    for a in arrays[1:]:
        append(out, a)
    return out
