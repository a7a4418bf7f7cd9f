"""The empty mode slot: the one definition of "no mode here".

Mode parameters are (B, K, 3, H, W) tensors with channels (w, mu, b). A slot that holds no mode
is ``(w, mu, b) = (0, 0, 1)``: zero weight (so it adds nothing to a mixture), a finite location,
and a positive scale (so every slot is a valid Laplacian and no consumer needs a special case).
Every producer of mode parameters (Algorithm 1, clustering, both presets, the kernels, the
cache readers, the training collate functions) pads with these helpers.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["EMPTY_SLOT", "empty_params", "fill_empty", "pad_slots"]

#: (w, mu, b) of a slot that holds no mode.
EMPTY_SLOT: tuple[float, float, float] = (0.0, 0.0, 1.0)


def fill_empty(out: Tensor, dim: int = -3) -> Tensor:
    """Fill ``out`` in place with empty slots; ``dim`` is the (w, mu, b) channel dimension.

    Returns:
        ``out``.
    """
    out.zero_()
    out.select(dim, 2).fill_(EMPTY_SLOT[2])
    return out


def empty_params(
    batch: int,
    slots: int,
    height: int,
    width: int,
    *,
    dtype: torch.dtype,
    device: torch.device | str | None = None,
) -> Tensor:
    """``slots`` empty slots per pixel.

    Shape:
        - output: (B, K, 3, H, W) with K = ``slots``
    """
    out = torch.empty(batch, slots, 3, height, width, dtype=dtype, device=device)
    return fill_empty(out, dim=2)


def pad_slots(params: Tensor, slots: int) -> Tensor:
    """Append empty slots along dim 1 up to ``slots`` (``params`` itself when it has as many).

    Raises:
        ValueError: ``params`` has more than ``slots`` slots (nothing is dropped silently).

    Shape:
        - params: (B, K, 3, H, W) or (K, 3, H, W)
        - output: (B, slots, 3, H, W) or (slots, 3, H, W)
    """
    dim = params.dim() - 4  # the K dimension
    k = params.shape[dim]
    if k > slots:
        raise ValueError(f"slots: expected at least the {k} slots the parameters hold, got {slots}")
    if k == slots:
        return params
    shape = list(params.shape)
    shape[dim] = slots - k
    pad = fill_empty(params.new_empty(shape), dim=dim + 1)
    return torch.cat([params, pad], dim)
