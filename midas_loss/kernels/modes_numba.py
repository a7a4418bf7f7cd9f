"""Compiled CPU kernel of Algorithm 1 (internal API; used by :func:`midas_loss.find_modes`).

The same parallel form as the torch code in :mod:`midas_loss.modes` (see its docstring for
the proof that it equals the paper's loop), for blocks of :data:`BLOCK` pixels of a row:

1. copy the block's bins into a contiguous buffer (from a copy of the whole row, read in runs
   of W contiguous elements);
2. in passes vectorized across the block's pixels, find for every bin where a left walk from
   it stops (the start of the ascending run ending there), where a right walk stops (the end
   of the descending run starting there), and whether it is a peak (``p > eps``, left edge not
   descending, right edge not ascending; kept as sets of 32-bit words);
3. the value rule's float64 sum of each pixel, vectorized across the block;
4. per pixel, list its peaks (the set bits) with their hills ``[L, R]``; a strict valley shared by two
   neighbouring hills goes to the peak extracted first (the higher one; on a tie the left one,
   as ``argmax`` returns the first maximum); order the peaks by value, descending, ties to the
   smaller bin (a stable sort; the fused target may skip it, see :func:`_block_modes`), and compute ``w``, ``mu`` and ``b`` of the first K intervals by direct sums over each
   interval with the torch code's formulas (``b`` splits the interval at ``floor(mu)``).

The edge and peak tests run in the input's dtype (``eps`` and ``sigma`` are cast to it, as
torch casts a Python scalar), so the peaks and hills are bit-for-bit those of the torch code
and the loop; the interval sums are added, and the formulas evaluated, in the torch
code's order, so on CPU the modes are the torch code's bit for bit too. Parallel over the B * H image rows. Steps 1-4 of one block are
:func:`_block_modes`, shared with the fused target kernel (:mod:`.target_numba`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .rank_numba import _rank_peaks
from .runtime import as_array, njit, run, scalar
from .values import _lower, _pixel_ok, _raise_invalid, _rows_valid

__all__ = ["count_modes_numba", "find_modes_numba"]


@njit(inline="always")
def _is_peak(before, value, after, eps, sigma):  # pragma: no cover - compiled
    """Algorithm 1's extraction seeds: ``value > eps``, the left edge not descending and the
    right edge not ascending (a missing neighbour is passed as -inf: never an edge)."""
    return (value > eps) & (not (before - value > sigma)) & (not (after - value > sigma))


@njit(inline="always")
def _count_plane(xp, xm, xn, eps, sigma, c, low, total):  # pragma: no cover - compiled
    """One plane of :func:`_count_kernel`: the peaks of bins ``xm`` (neighbours ``xp``, ``xn``)
    added to the counts ``c``, and the value rule's running minimum and sum updated."""
    for w in range(len(xm)):
        v = xm[w]
        c[w] += np.int32(_is_peak(xp[w], v, xn[w], eps, sigma))
        low[w] = _lower(low[w], v)
        total[w] += v


@njit()
def _count_kernel(first, step, x, eps, sigma, counts, check, valid):  # pragma: no cover - compiled
    """Per-pixel peak counts: one pass over the row's D planes, each a contiguous run of W
    elements; the first and last bin have one neighbour (the missing one, a plane of -inf, is
    never an edge). With ``check``, ``valid[row]``: whether the row's values pass (the rule
    of :mod:`.values`)."""
    nb, nd, nh, nw = x.shape
    pad = np.full(nw, -np.inf, x.dtype)  # in x's dtype: the edge tests stay in that dtype
    c = np.empty(nw, np.int32)  # the row's counts
    low = np.empty(nw, x.dtype)  # the value rule's running minimum and sum per pixel
    total = np.empty(nw, x.dtype)
    for row in range(first, nb * nh, step):
        b = row // nh
        h = row - b * nh
        x0 = x[b, 0, h]
        for w in range(nw):
            c[w] = 0
            low[w] = x0[w]
            total[w] = 0
        if nd == 1:
            _count_plane(pad, x0, pad, eps, sigma, c, low, total)
        elif nd > 1:
            _count_plane(pad, x0, x[b, 1, h], eps, sigma, c, low, total)
            for m in range(1, nd - 1):
                _count_plane(x[b, m - 1, h], x[b, m, h], x[b, m + 1, h], eps, sigma, c, low, total)
            _count_plane(x[b, nd - 2, h], x[b, nd - 1, h], pad, eps, sigma, c, low, total)
        for w in range(nw):
            counts[b, h, w] = c[w]
        if check:
            ok = True
            for w in range(nw):
                ok &= _pixel_ok(low[w], total[w])
            valid[row] = ok


#: Pixels of a row handled together: their bins are copied into a contiguous (D + 2, BLOCK)
#: buffer (a few tens of KiB, cache resident) so that the flag passes vectorize across pixels.
#: Passed to the kernel as an argument: compiled in as a constant it ran ~25% slower.
BLOCK = 32

# Trailing-zero count of an isolated bit of a 64-bit word by a de Bruijn multiplication.
_DE_BRUIJN = 0x03F79D71B4CB0A89
_DE_BRUIJN_TABLE = np.zeros(64, np.int64)
for _i in range(64):
    _DE_BRUIJN_TABLE[((_DE_BRUIJN << _i) % (1 << 64)) >> 58] = _i


@njit(inline="always")
def _load_row(x, b, h, lines, i):  # pragma: no cover - compiled
    """Copy the bins of row ``(b, h)`` of ``x`` (B, D, H, W) to ``lines[i, :, 0, :]``.

    The blocks then read their bins from this copy. Read straight from the volume, a block
    touches D cache lines H * W elements apart, too many streams for the hardware
    prefetchers; the whole row is read in D runs of W contiguous elements instead.
    """
    nd = x.shape[1]
    nw = x.shape[3]
    for m in range(nd):
        for w in range(nw):
            lines[i, m, 0, w] = x[b, m, h, w]


@njit(inline="always")
def _modes_scratch(nd, block, like):  # pragma: no cover - compiled
    """One thread's scratch for :func:`_block_modes` at D = ``nd``, ``block`` pixels, the dtype
    of the array ``like``: ``buf`` (D + 2, block), ``maps`` (2, D, block) int32 (where left and
    right walks stop), ``bits`` ((D + 31) // 32, block) uint32, ``start`` (block,) int32,
    ``ints`` (5, D) int32 (a pixel's hills
    ``lo`` / ``hi``, the extraction ``order``, sort scratch, peak bins), ``key`` (D,) and
    ``low`` (block,) (the value rule's running minimum) and ``acc`` (block,) float64 (its
    sum)."""
    return (
        np.empty((nd + 2, block), like.dtype),
        np.empty((2, nd, block), np.int32),
        np.empty(((nd + 31) // 32, block), np.uint32),
        np.empty(block, np.int32),
        np.empty((5, nd), np.int32),
        np.empty(nd, like.dtype),
        np.empty(block, like.dtype),
        np.empty(block, np.float64),
    )


@njit(inline="always")
def _interval_stats(buf, j, a, e, m, res, s):  # pragma: no cover - compiled
    """(w, mu, b) of the mode with peak ``m`` and interval ``[a, e]`` of pixel ``j`` of ``buf``
    (bins at rows 1 .. D) into ``res[s, :, j]``: the torch code's direct float64 sums over the
    interval in bin order, relative to the peak (:func:`midas_loss.modes._interval_stats`), so
    the same bits; a one-bin mode is exactly ``(p_m, m, 0)``."""
    w = 0.0
    w1 = 0.0
    for d in range(a, e + 1):
        v = np.float64(buf[d + 1, j])
        w += v
        w1 += np.float64(d - m) * v
    mu_r = w1 / w  # w >= p_m > eps >= 0
    mu = np.float64(m) + mu_r
    split = np.int64(np.floor(mu_r))  # relative to the peak, as the torch code
    l0 = 0.0
    l1 = 0.0
    r0 = 0.0
    r1 = 0.0
    for d in range(a, e + 1):
        v = np.float64(buf[d + 1, j])
        if d - m <= split:
            l0 += v
            l1 += np.float64(d - m) * v
        else:
            r0 += v
            r1 += np.float64(d - m) * v
    spread = (mu_r * l0 - l1) + (r1 - mu_r * r0)
    res[s, 0, j] = w
    res[s, 1, j] = mu
    res[s, 2, j] = max(spread / w, 0.0)


@njit(inline="always")
def _block_modes(x, b, h, w0, cols, nj, eps, sigma, k, any_order, scratch, res, kept, table):  # pragma: no cover - compiled
    """Steps 1-4 for ``nj <= block`` pixels of row ``(b, h)``: columns ``w0 .. w0 + nj - 1`` when
    ``cols[0] < 0``, else columns ``cols[:nj]``. The first
    ``kept[j] = min(n, k)`` modes of pixel j (n its peaks) go to ``res[:kept[j], :, j]`` in the
    volume's dtype, in extraction order (with ``any_order``, where ``n <= k``, possibly in bin
    order: then their mu is strictly increasing); the slots after them are not written.
    Returns whether the block's values pass the rule of :mod:`.values` (gathered columns: only
    their sums are tested). ``scratch``: from
    :func:`_modes_scratch`; ``res`` (>= k, 3, block), ``kept`` (block,).
    """
    buf, maps, bits, start, ints, key, low, acc = scratch
    lmap = maps[0]
    rmap = maps[1]
    lo = ints[0]
    hi = ints[1]
    order = ints[2]
    spare = ints[3]
    pk = ints[4]
    nd = x.shape[1]
    nq = (nd + 31) // 32  # 32-bit words of peak flags per pixel (32-bit lanes: twice as many per vector)
    magic = np.uint64(_DE_BRUIJN)
    pad = -np.inf  # virtual bins -1 and D: never an edge a walk crosses, never a peak
    one = np.uint64(1)
    # 1. The block's bins, contiguous and padded (the volume's stride along D is H * W), and
    #    the value rule's running minimum (contiguous blocks: the first pass).
    for j in range(nj):
        buf[0, j] = pad
        buf[nd + 1, j] = pad
        start[j] = 0
    for q in range(nq):
        for j in range(nj):
            bits[q, j] = 0
    if cols[0] < 0:
        # Through views starting at column w0: indexed by the loop variable alone, the accesses
        # are known to be contiguous (``w0 + j`` might wrap around, and compiles to a gather).
        first = x[b, 0, h, w0:]
        for j in range(nj):
            low[j] = first[j]
        for m in range(nd):
            src = x[b, m, h, w0:]
            dst = buf[m + 1]
            for j in range(nj):
                p = src[j]
                dst[j] = p
                low[j] = _lower(low[j], p)
    else:
        for j in range(nj):
            low[j] = 0  # not checked again
        for m in range(nd):
            for j in range(nj):
                buf[m + 1, j] = x[b, m, h, cols[j]]
    # 2. Vectorized over the block's pixels: where a left walk from each bin stops
    #    (``lmap``), peak flags as bit sets, and where a right walk stops (``rmap``).
    for m in range(nd):
        q = m >> 5
        sh = np.uint32(m & 31)
        for j in range(nj):
            v = buf[m + 1, j]
            pv = buf[m, j]
            nv = buf[m + 2, j]
            s = start[j]
            s = s if v - pv > sigma else m
            start[j] = s
            lmap[m, j] = s
            bits[q, j] |= np.uint32(_is_peak(pv, v, nv, eps, sigma)) << sh
    for j in range(nj):
        rmap[nd - 1, j] = nd - 1
    for m in range(nd - 2, -1, -1):
        for j in range(nj):
            r = rmap[m + 1, j]
            rmap[m, j] = r if buf[m + 1, j] - buf[m + 2, j] > sigma else m
    # 3. The value rule's float64 sum of each pixel (its minimum is taken in step 1).
    for j in range(nj):
        acc[j] = 0.0
    for m in range(nd):
        src = buf[m + 1]
        for j in range(nj):
            acc[j] += np.float64(src[j])
    ok = True
    for j in range(nj):
        ok &= _pixel_ok(low[j], acc[j])
    # 4. Per pixel: its peaks in bin order (set bits, lowest first), shared valleys,
    #    extraction order, interval sums.
    for j in range(nj):
        n = 0
        for q in range(nq):
            word = np.uint64(bits[q, j])
            while word != 0:
                t = word & (~word + one)  # lowest set bit
                m = q * 32 + table[(t * magic) >> np.uint64(58)]
                lo[n] = lmap[m, j]
                hi[n] = rmap[m, j]
                key[n] = buf[m + 1, j]
                pk[n] = m
                n += 1
                word ^= t
        # A valley shared by neighbouring hills belongs to the peak extracted first.
        for i in range(1, n):
            if hi[i - 1] == lo[i]:
                if key[i - 1] >= key[i]:
                    lo[i] += 1
                else:
                    hi[i - 1] -= 1
        # The extraction order: by value descending, ties to the smaller bin. With
        # ``any_order``, a pixel that keeps all its modes writes them in bin order instead,
        # if their mu (rounded to ``res``'s dtype) is strictly increasing in that order; it
        # always is (every mu lies in its own interval, and the intervals are disjoint); the
        # check guards that argument against rounding (else ranked after all).
        nk = min(n, k)
        ranked = not (any_order and n <= k)
        while True:
            if ranked:
                _rank_peaks(key, n, nk, order, spare)
            else:
                for i in range(n):
                    order[i] = i
            for s in range(nk):
                i = order[s]
                _interval_stats(buf, j, lo[i], hi[i], pk[i], res, s)
            if ranked:
                break
            increasing = True
            for s in range(1, nk):
                increasing &= res[s, 1, j] > res[s - 1, 1, j]
            if increasing:
                break
            ranked = True
        kept[j] = nk
    return ok


@njit()
def _modes_kernel(first, step, x, eps, sigma, k, out, block, table, check, valid):  # pragma: no cover - compiled
    """Modes (B, K, 3, H, W) into ``out``; with ``check``, ``valid[row]`` as in
    :func:`_count_kernel`."""
    nb, nd, nh, nw = x.shape
    # Scratch, allocated once per thread (see :func:`~.runtime.run`).
    scratch = _modes_scratch(nd, block, x)
    res = np.empty((k, 3, block), out.dtype)
    kept = np.empty(block, np.int64)
    cols = np.full(1, -1, np.int64)  # contiguous blocks of columns
    line = np.empty((1, nd, 1, nw), x.dtype)
    for row in range(first, nb * nh, step):
        b = row // nh
        h = row - b * nh
        _load_row(x, b, h, line, 0)
        ok = True
        for w0 in range(0, nw, block):
            nj = min(block, nw - w0)
            ok &= _block_modes(line, 0, 0, w0, cols, nj, eps, sigma, k, False, scratch, res, kept, table)
            for j in range(nj):
                for s in range(kept[j], k):  # unused slots: the empty slot (0, 0, 1)
                    res[s, 0, j] = 0.0
                    res[s, 1, j] = 0.0
                    res[s, 2, j] = 1.0
            # 4. The block's results, a contiguous run of each output plane.
            for s in range(k):
                for c in range(3):
                    dst = out[b, s, c, h, w0:]  # a view: contiguous stores (see step 1)
                    for j in range(nj):
                        dst[j] = res[s, c, j]
        if check:
            valid[row] = ok


def count_modes_numba(prob: Tensor, eps: float, sigma: float, check: str | None = None) -> Tensor:
    """Per-pixel mode counts (B, H, W), int64, of a float32/float64 CPU volume. ``check``: the
    argument name under which the values are checked as the kernel reads them (None: not)."""
    b, _, h, w = prob.shape
    counts = np.empty((b, h, w), dtype=np.int64)
    valid = _rows_valid(b * h, check)
    if counts.size:
        run(_count_kernel, b * h, as_array(prob.contiguous()), scalar(eps, prob.dtype), scalar(sigma, prob.dtype), counts,
            check is not None, valid)
    _raise_invalid(check, valid, prob)
    return torch.from_numpy(counts)


def find_modes_numba(
    prob: Tensor, eps: float, sigma: float, max_modes: int | None, check: str | None = None
) -> Tensor:
    """Modes (B, K, 3, H, W) of a float32/float64 CPU volume; K = ``max_modes`` or the largest
    count over pixels. ``check``: as in :func:`count_modes_numba` (the first kernel that reads
    the volume checks it)."""
    b, _, h, w = prob.shape
    x = as_array(prob.contiguous())
    e, s = scalar(eps, prob.dtype), scalar(sigma, prob.dtype)
    if max_modes is None:
        counts = count_modes_numba(prob, eps, sigma, check)
        k = int(counts.max()) if counts.numel() else 0
        check = None  # checked
    else:
        k = max_modes
    out = np.empty((b, k, 3, h, w), dtype=x.dtype)
    valid = _rows_valid(b * h, check)
    if out.size:
        run(_modes_kernel, b * h, x, e, s, k, out, BLOCK, _DE_BRUIJN_TABLE, check is not None, valid)
    _raise_invalid(check, valid, prob)
    return torch.from_numpy(out)
