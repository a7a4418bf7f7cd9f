"""Compiled CPU kernel of ADL's target (internal API; used by :func:`midas_loss.adl_target`).

The rules are those of :mod:`midas_loss.adl` (its module docstring), applied one pixel at a
time instead of vectorised over the image:

1. the row's labels are zeroed where invalid (non-finite, ``<= 0``, ``>= D``) into a row buffer,
   and each pixel reads its 1 x ``window`` labels from it with reflect padding;
2. ``window`` clusters one after another: the first starts at the centre label, each later one
   at the largest label not yet clustered; a cluster's first members are the labels in
   ``(max(s - r, 1e-6), min(s + r, D - 1))`` and it grows to those in
   ``(max(lo - r, 0), min(hi + r, D - 1))`` until it stops changing (the torch code runs a fixed
   ``window - 1`` growth steps: the growth only adds labels, so both reach the same fixed point);
   an empty cluster reads ``lo = D``, ``hi = 0``, as the release's sentinel does;
3. the weights and their normalisation with the torch code's operations in its order, in the
   label's compute dtype (float32 or float64): ``share = (1 / max(N - 1, 1)) * (1 - c)`` (torch's
   scalar-by-tensor division is a reciprocal and a product), ``w_k = share * n_k``,
   ``w_0 = w_0 + (c - share)``, then ``w / max(sum_k w_k, 1)`` with the sum taken in slot order;
   a cluster's mean is its labels summed in window order, divided by its size.

So the cluster sizes, weights and scales are the torch code's bit for bit (the growth's bounds
are computed with the same operations); a mean may differ from it in its last bit or two (in
float32; ``tests/test_adl_numba.py`` allows 4 ulp), where torch's sum over the window adds in
another order (for the 1 x 9 window, torch 2.x's inner reduction adds the ninth label to the
first before the others; an implementation detail not copied here). That moves the rendered
target by less than 1e-6.

``top_k``: the first pass writes every pixel's weights before normalisation and its means; the
``top_k`` largest weights are chosen by :func:`torch.topk` itself, on the same weights as the
torch code's, so that ties at the cut are resolved by torch's own rule whatever the platform;
a second pass keeps the chosen ones and normalises. Without ``top_k`` one pass does everything.

Cost: about ``window x (window + growth steps)`` comparisons per pixel; rows of pixels (B * H)
run on :func:`~midas_loss.kernels.runtime.run`'s threads, each with a few ``window``-long
buffers and one row buffer of scratch. Memory: the output only (and a (B, window, H, W) bool
mask with ``top_k``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .runtime import as_array, njit, run, scalar
from .slots_numba import EMPTY_B, EMPTY_MU, EMPTY_W

__all__ = ["adl_target_numba"]

#: The release's lower bound of a cluster's first step (its ``clamp(min=1e-6)``), as in adl.py.
FIRST_LOW = 1e-6


@njit(inline="always")
def _grow(left, member, start, radius, first_low, neg_high, num_bins, zero):  # pragma: no cover - compiled
    """One cluster of the labels ``left`` (0 where already clustered) from ``start``: its
    members into ``member``, grown until they stop changing.

    Both bounds are tested as the torch code tests them: ``left > max(lo - r, floor)`` and
    ``-left > max(-hi - r, -(D - 1))`` (negation is exact, so this is ``left < min(hi + r, D - 1)``).
    """
    nwin = left.shape[0]
    low = start - radius
    if low < first_low:
        low = first_low
    neg = -start - radius
    if neg < neg_high:
        neg = neg_high
    for j in range(nwin):
        member[j] = (left[j] > low) & (-left[j] > neg)
    while True:
        lo = num_bins  # the release's sentinels of an empty cluster: lo = D, -hi = 0
        neg_hi = zero
        for j in range(nwin):
            if member[j]:
                if left[j] < lo:
                    lo = left[j]
                if -left[j] < neg_hi:
                    neg_hi = -left[j]
        low = lo - radius
        if low < zero:
            low = zero
        neg = neg_hi - radius
        if neg < neg_high:
            neg = neg_high
        changed = False
        for j in range(nwin):
            now = (left[j] > low) & (-left[j] > neg)
            if now != member[j]:
                changed = True
                member[j] = now
        if not changed:
            return


@njit(inline="always")
def _clusters(vals, left, member, cnt, mu, centre, radius, first_low, neg_high, num_bins, zero, one):  # pragma: no cover
    """Sizes ``cnt`` (in the labels' dtype) and means ``mu`` of the ``window`` clusters of one
    pixel's window labels ``vals`` (zeroed where invalid); ``mu[0]`` is the centre label."""
    nwin = vals.shape[0]
    for j in range(nwin):
        left[j] = vals[j]
    for i in range(nwin):
        if i == 0:
            start = centre
        else:
            start = left[0]
            for j in range(1, nwin):
                if left[j] > start:
                    start = left[j]
        _grow(left, member, start, radius, first_low, neg_high, num_bins, zero)
        n = zero  # the size, counted in the labels' dtype (exact)
        total = zero
        for j in range(nwin):
            if member[j]:
                n += one
                total += vals[j]
                left[j] = zero
        cnt[i] = n
        mu[i] = total / (n if n > zero else one)
    mu[0] = centre


@njit(inline="always")
def _weights(cnt, w, center_weight, rest, zero, one):  # pragma: no cover - compiled
    """The torch code's weights from the cluster sizes: ``share * n_k``, slot 0 plus ``c - share``."""
    nwin = cnt.shape[0]
    total = zero
    for k in range(nwin):
        total += cnt[k]
    m = total - one
    if m < one:
        m = one
    share = (one / m) * rest
    for k in range(nwin):
        w[k] = share * cnt[k]
    w[0] = w[0] + (center_weight - share)


@njit(inline="always")
def _store(params, b, y, x, w, mu, scale, zero, one):  # pragma: no cover - compiled
    """Pixel ``(b, y, x)``'s slots: ``w / max(sum w, 1)`` (summed in slot order), ``mu`` and
    ``scale`` where the weight is positive, else empty slots (0, 0, 1)."""
    nwin = w.shape[0]
    total = zero
    for k in range(nwin):
        total += w[k]
    if total < one:
        total = one
    for k in range(nwin):
        v = w[k] / total
        if v > zero:
            params[b, k, 0, y, x] = v
            params[b, k, 1, y, x] = mu[k]
            params[b, k, 2, y, x] = scale
        else:
            params[b, k, 0, y, x] = EMPTY_W
            params[b, k, 1, y, x] = EMPTY_MU
            params[b, k, 2, y, x] = EMPTY_B


@njit()
def _adl_kernel(
    first, step, disp, num_bins, radius, center_weight, rest, scale, first_low, finish, params
):  # pragma: no cover - compiled (numba does not report coverage)
    """Rows ``first, first + step, ...`` of the (B * H) rows of ``disp`` (B, H, W) into ``params``
    (B, window, 3, H, W). ``finish``: the final slots; else (``top_k``) the weights before
    normalisation in ``params[:, :, 0]`` (0 for invalid centres) and the means in ``params[:, :, 1]``.
    """
    nb, nh, nw = disp.shape
    nwin = params.shape[1]
    pad = nwin // 2
    zero = disp.dtype.type(0)
    one = disp.dtype.type(1)
    neg_high = -(num_bins - one)
    row_buf = np.empty(nw, disp.dtype)
    vals = np.empty(nwin, disp.dtype)
    left = np.empty(nwin, disp.dtype)
    cnt = np.empty(nwin, disp.dtype)
    mu = np.empty(nwin, disp.dtype)
    w = np.empty(nwin, disp.dtype)
    member = np.empty(nwin, np.bool_)
    for row in range(first, nb * nh, step):
        b = row // nh
        y = row - b * nh
        for x in range(nw):
            v = disp[b, y, x]
            row_buf[x] = v if (v > zero) & (v < num_bins) else zero
        for x in range(nw):
            centre = row_buf[x]
            if not centre > zero:  # an invalid centre: empty slots
                for k in range(nwin):
                    params[b, k, 0, y, x] = EMPTY_W if finish else zero
                    params[b, k, 1, y, x] = EMPTY_MU
                    params[b, k, 2, y, x] = EMPTY_B
                continue
            for k in range(nwin):
                j = x + k - pad
                if j < 0:
                    j = -j
                elif j >= nw:
                    j = 2 * (nw - 1) - j
                vals[k] = row_buf[j]
            _clusters(vals, left, member, cnt, mu, centre, radius, first_low, neg_high, num_bins, zero, one)
            _weights(cnt, w, center_weight, rest, zero, one)
            if finish:
                _store(params, b, y, x, w, mu, scale, zero, one)
            else:
                for k in range(nwin):
                    params[b, k, 0, y, x] = w[k]
                    params[b, k, 1, y, x] = mu[k]


@njit()
def _keep_kernel(first, step, params, chosen, scale):  # pragma: no cover - compiled
    """The second pass with ``top_k``: the weights ``chosen`` (B, window, H, W) are kept, the
    others set to 0, then normalised and stored as in the first pass."""
    nb, nwin, _, nh, nw = params.shape
    zero = params.dtype.type(0)
    one = params.dtype.type(1)
    w = np.empty(nwin, params.dtype)
    mu = np.empty(nwin, params.dtype)
    for row in range(first, nb * nh, step):
        b = row // nh
        y = row - b * nh
        for x in range(nw):
            for k in range(nwin):
                w[k] = params[b, k, 0, y, x] if chosen[b, k, y, x] else zero
                mu[k] = params[b, k, 1, y, x]
            _store(params, b, y, x, w, mu, scale, zero, one)


def adl_target_numba(
    disp: Tensor,
    num_bins: int,
    *,
    window: int,
    radius: float,
    center_weight: float,
    scale: float,
    top_k: int | None,
) -> Tensor:
    """ADL's target on the CPU (the arguments already checked by :func:`midas_loss.adl_target`).

    Args:
        disp: Labels, float32 or float64 on the CPU (invalid ones are zeroed as they are read).
        num_bins: D.
        window, radius, center_weight, scale, top_k: As in :func:`midas_loss.adl_target`.

    Returns:
        Mode parameters (w, mu, b), slot 0 the centre label's mode, in ``disp``'s dtype.

    Shape:
        - disp: (B, H, W)
        - output: (B, window, 3, H, W)
    """
    dt = disp.dtype
    b, h, w = disp.shape
    x = as_array(disp.contiguous())
    params = torch.empty(b, window, 3, h, w, dtype=dt)
    out = as_array(params)
    finish = top_k is None or top_k >= window
    run(
        _adl_kernel, b * h, x, scalar(num_bins, dt), scalar(radius, dt), scalar(center_weight, dt),
        scalar(1.0 - center_weight, dt), scalar(scale, dt), scalar(FIRST_LOW, dt), finish, out,
    )
    if not finish:
        # torch's own choice among tied weights (the torch code's topk on the same values)
        _, index = torch.topk(params[:, :, 0], k=int(top_k), dim=1)  # type: ignore[arg-type]
        chosen = torch.zeros(b, window, h, w, dtype=torch.bool).scatter_(1, index, True)
        run(_keep_kernel, b * h, out, as_array(chosen), scalar(scale, dt))
    return params
