"""Small tensor primitives shared by the vectorized algorithms (internal API): running
max/min scans and packed (value, index) ordering keys."""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.schedule import device_schedule

__all__ = ["pack_order_key", "running_max", "running_min_reversed", "unpack_order_index"]


def _log_scan(x: Tensor, dim: int, op, reverse: bool) -> Tensor:
    """Inclusive running ``op`` along ``dim`` by ceil(log2(n)) shifted passes (ping-pong
    buffers, no aliasing); returns a tensor holding the result (possibly ``x`` itself)."""
    n = x.shape[dim]
    step = 1
    src, dst = x, None
    while step < n:
        if dst is None:
            dst = torch.empty_like(x)
        if reverse:
            op(src.narrow(dim, 0, n - step), src.narrow(dim, step, n - step), out=dst.narrow(dim, 0, n - step))
            dst.narrow(dim, n - step, step).copy_(src.narrow(dim, n - step, step))
        else:
            op(src.narrow(dim, step, n - step), src.narrow(dim, 0, n - step), out=dst.narrow(dim, step, n - step))
            dst.narrow(dim, 0, step).copy_(src.narrow(dim, 0, step))
        src, dst = dst, src
        step *= 2
    return src


def running_max(x: Tensor, dim: int) -> Tensor:
    """Inclusive running maximum along ``dim`` (may reuse ``x``'s memory).

    On a CPU a log-step scan: ``torch.cummax`` also computes arg-indices and is an order of
    magnitude slower there for the small integer tensors used here; ceil(log2(n)) shifted
    maxima give the same values. On the accelerator's schedule one ``cummax`` (one launch
    instead of about 6 * log2(n)).
    """
    if device_schedule(x.device):
        return torch.cummax(x, dim).values
    return _log_scan(x, dim, torch.maximum, reverse=False)


def running_min_reversed(x: Tensor, dim: int) -> Tensor:
    """Inclusive running minimum along ``dim`` from the far end (may reuse ``x``'s memory);
    log-step or one ``cummin``, as :func:`running_max`."""
    if device_schedule(x.device):
        return torch.cummin(x.flip(dim), dim).values.flip(dim)
    return _log_scan(x, dim, torch.minimum, reverse=True)


def pack_order_key(values: Tensor, index: Tensor, valid: Tensor, n: int) -> Tensor:
    """Unique int64 ordering keys: larger value first, ties to the smaller index.

    ``values`` must be non-negative and of at most 32 bits (float16, bfloat16, float32); their
    IEEE bit patterns are monotone in the value, so ``bits * 2**16 + (n - 1 - index)`` orders
    exactly as (value descending, index ascending). Invalid entries get key -1.

    Shape:
        - values, index, valid: any common broadcastable shape.
        - output: the broadcast shape, int64.
    """
    if values.dtype == torch.float32:
        bits = values.view(torch.int32).to(torch.int64)
    elif values.dtype in (torch.float16, torch.bfloat16):
        bits = values.view(torch.int16).to(torch.int64)
    else:  # pragma: no cover - guarded by callers
        raise TypeError(f"pack_order_key: unsupported dtype {values.dtype}")
    key = bits * 65536 + (n - 1 - index.to(torch.int64))
    return torch.where(valid, key, torch.full_like(key, -1))


def unpack_order_index(key: Tensor, n: int) -> Tensor:
    """Inverse of :func:`pack_order_key` for the index part (garbage where key == -1)."""
    return (n - 1) - torch.remainder(key, 65536)
