"""Vectorized kernel of the dominant-modal estimator (DME, ADL, CVPR 2024).

The kernel behind :func:`midas_loss.estimators.dme` (internal API). Everything works on whole volumes
(B, D, H, W) with per-pixel mode bounds of shape (B, 1, H, W); no per-pixel Python loop, no
branch on tensor data, no host synchronisation.

How a mode's bounds are found without (D+1)-wide index tensors: the blurred curve carries a
``+inf`` sentinel bin on each side (:func:`blurred_curve`), so the "rises" ``b_{j+1} > b_j`` and
"falls" ``b_j < b_{j-1}`` are boolean (B, D, H, W) tensors in which the ends of the D axis
always count. The right end is the first rise at or after the argmax (``max`` over the
booleans returns the first ``True``) and the left end the last fall at or before it (an integer
``amax`` of the booleans times a broadcast (1, D, 1, 1) small-integer ramp), so the only
full-size temporaries are booleans and int16, never an int64 or float index volume.

The blurred curve is kept in float64 (see :func:`dominant_modal`), and the volume is processed
in chunks of rows (:func:`dominant_modal_chunked`): on a CPU the passes then run from cache; on
the accelerator's schedule the chunks are large (:data:`~midas_loss.kernels.chunks.DME_DEVICE_ELEMENTS`
volume elements, about 16 bytes of temporaries each at the peak) and each one costs about 95
operations (kernel launches), whatever D, H and W.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.dtypes import index_dtype
from . import chunks

__all__ = [
    "blur_dtype",
    "blurred_curve",
    "curve_views",
    "dominant_modal",
    "dominant_modal_chunked",
    "in_window",
    "mode_window",
    "moments",
]


def blur_dtype(device: torch.device) -> torch.dtype:
    """The dtype of the blurred curve: float64 (float32 where the device has no float64)."""
    return torch.float32 if device.type == "mps" else torch.float64


def blurred_curve(x: Tensor) -> Tensor:
    """The width-5 box sum of ``x`` along dim 1 (zero padding) with a ``+inf`` bin on each side.

    ``out[:, j + 1] = x[:, j-2] + x[:, j-1] + x[:, j] + x[:, j+1] + x[:, j+2]`` (missing bins are
    0), added left to right in :func:`blur_dtype`, and ``out[:, 0] = out[:, D + 1] = inf``. Every
    bin adds its window in the same order, so two neighbouring bins whose windows hold the same
    values (a flat stretch of the blurred curve in exact arithmetic, e.g. all bins when D <= 3,
    or a narrow peak) get bit-identical sums: the mode rule compares neighbours with strict
    inequalities, so rounding must not invent a rise. The ADL rule divides by 5 (a box *mean*);
    a positive scale changes none of the comparisons, so the division is skipped.

    Shape:
        - x: (B, D, H, W)
        - output: (B, D + 2, H, W)
    """
    d = x.shape[1]
    # Padded in the blur's dtype: adding float32 slices into a float64 sum in place would cast
    # each slice into a temporary (20 instead of 16 bytes per element at the peak).
    padded = F.pad(x.to(blur_dtype(x.device)), (0, 0, 0, 0, 3, 3))
    out = padded[:, : d + 2] + padded[:, 1 : d + 3]
    for shift in range(2, 5):
        out += padded[:, shift : shift + d + 2]
    out[:, :: d + 1].fill_(float("inf"))
    return out


def curve_views(curve: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Views of a :func:`blurred_curve` (B, D + 2, H, W): its inner bins ``b_j``, and
    ``b_{j-1}`` and ``b_{j+1}``, each (B, D, H, W)."""
    d = curve.shape[1] - 2
    return curve[:, 1 : d + 1], curve[:, :d], curve[:, 2:]


def mode_window(
    views: tuple[Tensor, Tensor, Tensor], ramp: Tensor
) -> tuple[Tensor, Tensor]:
    """Bounds ``(lo, hi)`` (inclusive) of the main mode of a :func:`blurred_curve` (given by its
    :func:`curve_views`) around its argmax.

    With ``a`` the first argmax of the curve's inner bins: the right end ``r`` is the last bin
    before the curve rises again (``D-1`` if it never does), the left end ``l`` the nearest bin
    at or left of ``a`` below which it rises again (``0`` if none). If the mode is lopsided,
    ``|2a - l - r| >= 3``, the symmetric window ``a ± min(r - a, a - l)`` is used instead.

    Shape:
        - views: 3 x (B, D, H, W), D >= 2, from a curve with ``+inf`` sentinels
        - ramp: (1, D, 1, 1), ``arange(D)`` in ``index_dtype(D)``
        - lo, hi: (B, 1, H, W), int64
    """
    inner, below, above = views
    a = inner.argmax(1, keepdim=True)
    # Right end: the first i >= a with b_{i+1} > b_i (b_D = inf: there is one).
    rise = torch.gt(above, inner)
    rise &= ramp >= a
    right = rise.max(1, keepdim=True).indices
    del rise
    # Left end: the last i <= a with b_i < b_{i-1} (b_{-1} = inf: bin 0 always counts).
    fall = torch.lt(inner, below)
    fall &= ramp <= a
    left = (fall * ramp).amax(1, keepdim=True)
    del fall
    to_right, to_left = right - a, a - left
    half = torch.minimum(to_right, to_left)
    lopsided = (to_left - to_right).abs_() >= 3  # |2a - l - r|
    lo = torch.where(lopsided, a - half, left)
    hi = torch.where(lopsided, a + half, right)
    return lo, hi


def in_window(lo: Tensor, hi: Tensor, ramp: Tensor) -> Tensor:
    """Boolean (B, D, H, W) membership of bins 0..D-1 (``ramp``, (1, D, 1, 1)) in the
    per-pixel windows [lo, hi]."""
    inside = ramp >= lo
    inside &= ramp <= hi
    return inside


def moments(x: Tensor, keep: Tensor, basis: Tensor, zero: Tensor) -> tuple[Tensor, Tensor]:
    """Mass and first moment of ``x`` restricted to ``keep``, each (B, 1, H, W).

    The moment is taken about the middle bin ``c = (D - 1) / 2`` (the expectation is
    ``c + moment / mass``), which halves the size of the summed terms and so the rounding error
    in float32. Both sums come from one batched matrix product with ``basis``, the (B, 2, D)
    matrix ``[1; d - c]``, so the masked volume is read once (``zero``: a 0-d zero of ``x``'s
    dtype).
    """
    b, d, h, w = x.shape
    kept = torch.where(keep, x, zero)
    sums = torch.bmm(basis, kept.view(b, d, h * w)).view(b, 2, h, w)
    mass, moment = sums.split(1, 1)
    return mass, moment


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
    b, d = x.shape[:2]
    ramp = torch.arange(d, dtype=index_dtype(d), device=x.device).view(1, d, 1, 1)
    with torch.no_grad():  # the windows carry no gradient
        views = curve_views(blurred_curve(x))
        lo1, hi1 = mode_window(views, ramp)
        first = in_window(lo1, hi1, ramp)
        views[0].masked_fill_(first, 0)
        lo2, hi2 = mode_window(views, ramp)
        del views
        second = in_window(lo2, hi2, ramp)
        second &= ~first
    x = x.to(compute_dtype)
    centre = (d - 1) / 2
    offsets = torch.arange(-centre, d - centre, dtype=x.dtype, device=x.device)  # d - c, exact
    basis = torch.stack((torch.ones_like(offsets), offsets)).expand(b, 2, d)
    zero = offsets.new_zeros(())
    mass1, moment1 = moments(x, first, basis, zero)
    del first
    mass2, moment2 = moments(x, second, basis, zero)
    del second
    keep_first = mass1 >= mass2
    mass = torch.where(keep_first, mass1, mass2)
    offset = torch.where(keep_first, moment1, moment2) / mass.clamp_min(torch.finfo(x.dtype).tiny)
    # The expectation of a mode lies inside its window in exact arithmetic; the division can
    # round a hair outside (e.g. -2e-15 for a mode at bin 0), so it is clamped back.
    estimate = torch.clamp(
        offset + centre, torch.where(keep_first, lo1, lo2), torch.where(keep_first, hi1, hi2)
    )
    # An empty mode has mass 0 and moment 0: its estimate is 0, not the centre.
    return torch.where(mass > 0, estimate, offset).squeeze(1)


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
