"""Vectorized kernel of the dominant-modal estimator (DME, ADL, CVPR 2024).

The kernel behind :func:`midas_loss.estimators.dme` (internal API). Everything works on whole volumes
(B, D, H, W) with per-pixel mode bounds of shape (B, 1, H, W); no per-pixel Python loop, no
branch on tensor data, no host synchronisation.

How a mode's bounds are found without (D+1)-wide index tensors: the "rises" ``b_j > b_{j-1}``
and "falls" ``b_j < b_{j-1}`` of the blurred curve are boolean (B, D-1, H, W) tensors; the
right end is the first rise after the argmax and the left end the last fall at or before it.
Each is read off with one integer ``amax`` of the booleans (restricted to the right or left of
the argmax) times a broadcast (1, D-1, 1, 1) small-integer ramp, so the only full-size
temporaries are booleans and int16, never a repeated int64 or float index volume.

The blurred curve is kept in float64 (see :func:`dominant_modal`), and the volume is processed
in chunks of rows (:func:`dominant_modal_chunked`) so that, on a CPU, the passes run from cache
and the temporaries stay a few MiB whatever the volume's size.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.dtypes import index_dtype
from . import chunks

__all__ = [
    "blur_dtype",
    "box_sum5",
    "dominant_modal",
    "dominant_modal_chunked",
    "in_window",
    "mode_window",
    "moments",
]


def box_sum5(x: Tensor) -> Tensor:
    """Sum over a width-5 window along dim 1 with zero padding, same size.

    ``out[:, j] = x[:, j-2] + x[:, j-1] + x[:, j] + x[:, j+1] + x[:, j+2]`` (missing bins are 0),
    added left to right. Every bin adds its window in the same order, so two neighbouring bins
    whose windows hold the same non-zero values (a flat stretch of the blurred curve in exact
    arithmetic, e.g. all bins when D <= 3, or a narrow peak) get bit-identical sums: the mode
    rule compares neighbours with strict inequalities, so rounding must not invent a rise. The
    ADL rule divides by 5 (a box *mean*); a positive scale changes none of the comparisons, so
    the division is skipped.

    Shape:
        - x: (B, D, H, W)
        - output: (B, D, H, W)
    """
    out = torch.empty_like(x)
    out[:, :2] = 0
    out[:, 2:] = x[:, :-2]
    out[:, 1:] += x[:, :-1]
    out += x
    out[:, :-1] += x[:, 1:]
    out[:, :-2] += x[:, 2:]
    return out


def mode_window(blur: Tensor) -> tuple[Tensor, Tensor]:
    """Bounds ``(lo, hi)`` (inclusive) of the main mode of ``blur`` around its argmax.

    With ``a`` the first argmax: the right end ``r`` is the last bin before the curve rises
    again (``D-1`` if it never does), the left end ``l`` the nearest bin at or left of ``a``
    below which it rises again (``0`` if none). If the mode is lopsided,
    ``|2a - l - r| >= 3``, the symmetric window ``a ± min(r - a, a - l)`` is used instead.

    Shape:
        - blur: (B, D, H, W), D >= 2
        - lo, hi: (B, 1, H, W), in ``index_dtype(2 * D)``
            (:func:`midas_loss.core.dtypes.index_dtype`: ``2 a - l - r`` must fit)
    """
    d = blur.shape[1]
    idt = index_dtype(2 * d)
    a = blur.argmax(1, keepdim=True).to(idt)
    ramp = torch.arange(1, d, dtype=idt, device=blur.device).view(1, d - 1, 1, 1)
    left, right = blur[:, :-1], blur[:, 1:]
    # Right end: the first j > a with b_j > b_{j-1} gives r = j - 1, or r = D - 1 if none.
    # max_j [rise_j and j > a] * (D - j) is D - j_first (0 when there is none).
    rise = torch.gt(right, left)
    rise &= ramp > a
    right_end = (d - 1) - (rise * (d - ramp)).amax(1, keepdim=True)
    del rise
    # Left end: the last j <= a with b_j < b_{j-1}, or 0 if none (bin 0 always counts).
    fall = torch.lt(right, left)
    fall &= ramp <= a
    left_end = (fall * ramp).amax(1, keepdim=True)
    del fall
    half = torch.minimum(right_end - a, a - left_end)
    lopsided = (2 * a - left_end - right_end).abs() >= 3
    lo = torch.where(lopsided, a - half, left_end)
    hi = torch.where(lopsided, a + half, right_end)
    return lo, hi


def in_window(lo: Tensor, hi: Tensor, num_bins: int) -> Tensor:
    """Boolean (B, D, H, W) membership of bins 0..D-1 in the per-pixel windows [lo, hi]."""
    idx = torch.arange(num_bins, dtype=lo.dtype, device=lo.device).view(1, num_bins, 1, 1)
    inside = idx >= lo
    inside &= idx <= hi
    return inside


def moments(x: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
    """Mass and first moment of ``x`` restricted to ``keep``, each (B, H, W).

    The moment is taken about the middle bin ``c = (D - 1) / 2`` (the expectation is
    ``c + moment / mass``), which halves the size of the summed terms and so the rounding error
    in float32. Both sums come from one batched matrix product with a (2, D) matrix
    ``[1; d - c]``, so the masked volume is read once.
    """
    b, d, h, w = x.shape
    kept = torch.where(keep, x, 0)
    centre = (d - 1) / 2
    basis = torch.stack(
        (
            torch.ones(d, dtype=x.dtype, device=x.device),
            torch.arange(d, dtype=x.dtype, device=x.device) - centre,
        )
    )
    sums = torch.matmul(basis, kept.reshape(b, d, h * w))  # (B, 2, H*W)
    return sums[:, 0].reshape(b, h, w), sums[:, 1].reshape(b, h, w)


def blur_dtype(device: torch.device) -> torch.dtype:
    """The dtype of the blurred curve: float64 (float32 where the device has no float64)."""
    return torch.float32 if device.type == "mps" else torch.float64


def dominant_modal(x: Tensor, compute_dtype: torch.dtype) -> Tensor:
    """The DME rule; the expectation (B, H, W) of the dominant mode, renormalised.

    The blurred curve and its comparisons are in float64 whatever ``x``'s dtype: a sum of five
    float32 (or half) values is then exact for any probability volume, so the windows are those
    of the rule in exact arithmetic and do not depend on summation order or device (in float32,
    rounding decides rises and falls on nearly flat stretches). The masses and moments are in
    ``compute_dtype``. A pixel whose chosen mode holds no mass (e.g. an all-zero pixel) gives
    0, where the ADL release divides 0 by 0.

    Shape:
        - x: (B, D, H, W), D >= 2
        - output: (B, H, W)
    """
    d = x.shape[1]
    blur = box_sum5(x.detach().to(blur_dtype(x.device)))  # the windows carry no gradient
    lo1, hi1 = mode_window(blur)
    first = in_window(lo1, hi1, d)
    blur.masked_fill_(first, 0)
    lo2, hi2 = mode_window(blur)
    del blur
    second = in_window(lo2, hi2, d)
    second &= ~first
    x = x.to(compute_dtype)
    mass1, moment1 = moments(x, first)
    del first
    mass2, moment2 = moments(x, second)
    del second
    tiny = torch.finfo(x.dtype).tiny
    keep_first = mass1 >= mass2
    centre = (d - 1) / 2
    offset = torch.where(
        keep_first, moment1 / mass1.clamp_min(tiny), moment2 / mass2.clamp_min(tiny)
    )
    # The expectation of a mode lies inside its window in exact arithmetic; the division can
    # round a hair outside (e.g. -2e-15 for a mode at bin 0), so it is clamped back.
    lo = torch.where(keep_first, lo1.squeeze(1), lo2.squeeze(1)).to(x.dtype)
    hi = torch.where(keep_first, hi1.squeeze(1), hi2.squeeze(1)).to(x.dtype)
    estimate = torch.clamp(offset + centre, lo, hi)
    # An empty mode has mass 0 and moment 0: its estimate is 0, not the centre.
    return torch.where(torch.maximum(mass1, mass2) > 0, estimate, offset)


def dominant_modal_chunked(x: Tensor, compute_dtype: torch.dtype) -> Tensor:
    """:func:`dominant_modal` over chunks of rows (each converted to its dtypes on the fly). The
    windows are per pixel, so the chunks only move the last bits of the mass and moment sums
    (the matrix product's blocking).

    Shape:
        - x: (B, D, H, W), D >= 2
        - output: (B, H, W), in ``compute_dtype``
    """
    b, d, h, w = x.shape
    budget = chunks.budget_for(x.device, chunks.DME_CPU_ELEMENTS, chunks.DME_DEVICE_ELEMENTS)
    parts = list(chunks.chunk_slices(b, h, d * w, budget))
    if len(parts) == 1:
        return dominant_modal(x, compute_dtype)
    out = x.new_empty((b, h, w), dtype=compute_dtype)
    for bs, hs in parts:
        out[bs, hs] = dominant_modal(x[bs, :, hs], compute_dtype)
    return out
