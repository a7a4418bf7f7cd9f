"""The release's mode split (``preset="official"``): :func:`official_find_modes`.

This reproduces what the authors' released code (xxxupeng/MIDAS at 98b5a0f, ``generation.py``:
``mode_split`` / ``mode_fit``) computes, vectorized over all pixels, for users who want the
release's numbers. The paper preset's Algorithm 1 lives in :mod:`midas_loss.modes`.

The release was read, not copied: the rules below are our statement of its behaviour, pinned
down by tests that run the release's own functions on random inputs (``tests/test_official.py``,
opt-in through the ``MIDAS_RELEASE`` environment variable).

How :func:`official_find_modes` stays fast
------------------------------------------
The release runs five rounds of "argmax, find the two edges, zero the span" over the whole
volume (about 50 full passes). Here the edge map splits every pixel's bins into *cells*
``[e_j, e_{j+1}]`` between consecutive edges; a round always takes one whole cell, and two
neighbouring cells share only their boundary bin. So one backward scan over the bins (a Python
loop over the D bins, each step a few operations vectorized over all pixels) gives, for every
bin, the suffix (to the end of its cell) sums of ``p``, ``1`` and ``d * p`` and the suffix
maximum of ``p``. The rounds then work on per-cell keys (the cell's maximum, at its first bin)
through a two-level (sqrt(D) blocks) maximum structure: a round costs a few operations on
per-pixel vectors and ``sqrt(D)``-sized slices instead of full passes; the mode's ``(w, mu, b)``
follows from the suffix sums by gathers (``b`` splits at ``floor(mu)``), with the shared
boundary bins added or removed by hand. Sums restart at every cell, so their rounding error
scales with the cell's own mass (float32 results agree with the release's float32 ones to
~1e-4 in mu and b, float64 ones to ~1e-13). Large images are processed in row chunks
(:data:`CHUNK_ELEMENTS` volume elements each), which bounds the working memory to about 10
chunk-sized arrays.

On the accelerator's schedule (a GPU, or ``MIDAS_SCHEDULE=device``;
:mod:`midas_loss.core.schedule`) the same float operations run in an arrangement with far
fewer operations (kernel launches), in chunks of
:data:`midas_loss.kernels.chunks.OFFICIAL_DEVICE_ELEMENTS`: :mod:`._device_modes`. The results
are the same bit for bit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..core.checks import check_number, check_volume
from ..core.dtypes import compute_dtype
from ..core.schedule import device_schedule
from ..kernels import chunks
from ..kernels.chunks import row_ranges, rows_per_chunk
from ._device_modes import span_modes, split_device, split_tables

__all__ = ["CHUNK_ELEMENTS", "RELEASE_ROUNDS", "official_find_modes"]

#: Row chunks hold at most this many volume elements (D * rows * W) per chunk (internal API),
#: which bounds the working memory (about 10 chunk-sized arrays) independently of the image
#: size; 8192 pixels at D = 192 keeps the per-round gathers in cache (larger chunks are slower).
CHUNK_ELEMENTS: int = 3 << 19

#: Rounds in the release: of the mode split (slots per member and pixel) and of the clustering
#: (output slots).
RELEASE_ROUNDS: int = 5


def _split_chunk(src: Tensor, eps: float, rounds: int, dtype: torch.dtype) -> Tensor:
    """Official mode split of ``src`` (D, n) (read only); returns (rounds, 3, n) in ``dtype``."""
    num_bins, n = src.shape
    device = src.device
    last = num_bins - 1
    # Per-bin tables. ``base`` holds (p[d], 1, d * p[d]) and ``suf`` their suffix sums within
    # the cell: suf[d] = (sum of p, number of bins, sum of x * p[x]) from d to the end of d's
    # cell, so one fused operation per bin runs all three recurrences.
    base = torch.empty(3, num_bins, n, dtype=dtype, device=device)
    x = base[0]
    x.copy_(src)
    base[1] = 1.0
    bins = torch.arange(num_bins, dtype=dtype, device=device).unsqueeze(1)
    torch.mul(x, bins, out=base[2])

    # --- edge map, once, on the original distribution -------------------------------------
    # diff[d] = p[d] - p[d-1] (p[-1] = 0); bin d <= D-2 is an edge when
    #   (diff[d] < eps and diff[d+1] > eps) or (diff[d] < -eps and diff[d+1] > -eps);
    # bins 0 and D-1 are edges. diff[0] only ever matters for bin 0, which is forced.
    # A cell starts at every edge except bin D-1, which belongs to the last cell (so that a
    # peak at bin D-1 yields its mode; see official_find_modes). cont[d] = 1 where bin d
    # continues the cell of bin d-1.
    cont_b = torch.ones(num_bins, n, dtype=torch.bool, device=device)
    if num_bins >= 3:
        dif = x[1:] - x[:-1]  # dif[i] = diff[i + 1]
        cur, nxt = dif[:-1], dif[1:]  # diff[d], diff[d+1] for d = 1..D-2
        edge = ((cur < eps) & (nxt > eps)).logical_or_((cur < -eps) & (nxt > -eps))
        torch.logical_not(edge, out=cont_b[1:-1])
        del dif, cur, nxt, edge
    cont_b[0] = False
    cont = cont_b.to(dtype)
    del cont_b

    # --- one backward scan over the bins, vectorized over the pixels ----------------------
    # kint[d] = max of p from d+1 to the end of d's cell (0 if none); smax[d] = max from d.
    suf = torch.empty_like(base)
    kint = torch.empty_like(x)
    smax = torch.empty_like(x)
    xs, cs, ks, ms = (t.unbind(0) for t in (x, cont, kint, smax))
    bs, ss = base.unbind(1), suf.unbind(1)
    ss[last].copy_(bs[last])
    ms[last].copy_(xs[last])
    ks[last].zero_()
    for d in range(last - 1, -1, -1):
        c = cs[d + 1]
        torch.addcmul(bs[d], ss[d + 1], c, out=ss[d])
        torch.mul(ms[d + 1], c, out=ks[d])
        torch.maximum(xs[d], ks[d], out=ms[d])
    del xs, cs, bs, ss, ks, ms

    # --- per-cell keys (at the cell's first bin) in a two-level maximum structure ---------
    # key = the cell's current maximum over its remaining own bins, -1 off cell starts and
    # for removed cells; pixel-major, in blocks of ceil(sqrt(D)) bins with one maximum per
    # block (bmax, block-major). Argmax is "max, then the first index equal to it", with
    # float operations only (torch's CPU argmax and integer reductions are slow).
    key_d = torch.addcmul(smax, cont, smax + 1.0, value=-1.0)  # smax at starts, else -1
    del smax, cont
    block = math.isqrt(last) + 1 if num_bins > 1 else 1  # ceil(sqrt(D)) or more
    nblocks = -(-num_bins // block)
    full = num_bins // block
    bmax = torch.full((nblocks, n), -1.0, dtype=dtype, device=device)
    if full:
        torch.amax(key_d[: full * block].view(full, block, n), 1, out=bmax[:full])
    if full < nblocks:
        torch.amax(key_d[full * block :], 0, out=bmax[full])
    width = nblocks * block
    key = torch.full((n, width), -1.0, dtype=dtype, device=device)
    key[:, :num_bins] = key_d.t()
    del key_d
    key_flat, key_rows, bmax_flat = key.view(-1), key.view(n * nblocks, block), bmax.view(-1)
    # 1-D index_select is the fast gather on CPU
    tab_flat = [t.view(-1) for t in (suf[0], suf[2], suf[1], kint, x)]
    pix = torch.arange(n, device=device)
    pix_rows, pix_keys = pix * nblocks, pix * width
    pix2 = torch.cat([pix, pix])
    block_ids = torch.arange(nblocks, dtype=dtype, device=device).unsqueeze(1)
    in_block = torch.arange(block, dtype=dtype, device=device)

    def first_max(values: Tensor, top: Tensor, ids: Tensor, dim: int) -> Tensor:
        """First index along ``dim`` where ``values`` equals its maximum ``top``."""
        gap = torch.sign(top.unsqueeze(dim) - values)  # 0 at the maxima, else 1
        return torch.add(ids, gap, alpha=float(values.shape[dim])).amin(dim).long()

    def at(channel: int, idx: Tensor) -> Tensor:  # tab[channel][idx[i], i]
        return tab_flat[channel].index_select(0, idx * n + pix)

    prev_l = torch.full((rounds, n), -1, dtype=torch.long, device=device)
    prev_r = torch.full((rounds, n), -1, dtype=torch.long, device=device)
    out = torch.empty(rounds, 3, n, dtype=dtype, device=device)
    for k in range(rounds):
        # leftmost cell holding the largest remaining value (= the release's argmax, first
        # occurrence among the remaining bins)
        val = bmax.amax(0)
        bi = first_max(bmax, val, block_ids, 0)
        lo = bi * block + first_max(key_rows.index_select(0, pix_rows + bi), val, in_block, 1)
        active = val > 0  # max 0: only zeros remain, the release then emits an empty mode
        ps_lo, qs_lo, p_lo = at(0, lo), at(1, lo), at(4, lo)
        own_end = lo + at(2, lo).long() - 1
        ext = own_end < last  # the span's right end is the next cell's first bin
        hi = own_end + ext
        kint_hi, p_hi = at(3, hi), at(4, hi)
        p_lo = p_lo * (prev_r[:k] == lo).any(0)  # 0 unless already removed
        p_hi = p_hi * (ext & ~(prev_l[:k] == hi).any(0))  # 0 unless it joins the span
        out[k, 0], out[k, 1], out[k, 2] = span_modes(
            lo, hi, own_end, ps_lo, qs_lo, p_lo, p_hi, active, eps, lambda i: (at(0, i), at(1, i))
        )

        # remove the cell; its right neighbour loses its first bin (its key drops to the
        # maximum of its remaining bins)
        prev_l[k] = torch.where(active, lo, -1)
        prev_r[k] = torch.where(active, hi, -1)
        key_flat.index_copy_(0, pix_keys + lo, torch.where(active, -1.0, val))
        at_hi = pix_keys + hi
        cur_hi = key_flat.index_select(0, at_hi)
        key_flat.index_copy_(
            0, at_hi, torch.where(active & ext, torch.minimum(cur_hi, kint_hi), cur_hi)
        )
        blocks = torch.cat([lo // block, hi // block])
        bmax_flat.index_copy_(
            0, blocks * n + pix2, key_rows.index_select(0, pix2 * nblocks + blocks).amax(1)
        )
    return out


def official_find_modes(
    prob: Tensor,
    *,
    eps: float = 1e-3,
    rounds: int = RELEASE_ROUNDS,
    check_values: bool = True,
) -> Tensor:
    """Split each pixel's distribution into modes with the release's edge rule (official preset).

    Rules (xxxupeng/MIDAS ``generation.py``, ``mode_split`` and ``mode_fit``):

    * An edge map is computed once, on the original distribution: with
      ``diff[d] = p[d] - p[d-1]`` (``p[-1] = 0``), bin ``d <= D-2`` is an edge when
      ``(diff[d] < eps and diff[d+1] > eps) or (diff[d] < -eps and diff[d+1] > -eps)``
      (strict comparisons, in the compute dtype); bins 0 and D-1 are always edges.
    * Exactly ``rounds`` extraction rounds per pixel, whatever the peak height. Each round
      takes ``a = argmax`` of the remaining distribution (first index on ties) and the span from
      the nearest edge ``<= a`` to the nearest edge ``> a``, both inclusive (this walks over
      flat tops, unlike Algorithm 1). ``w`` = remaining mass of the span,
      ``mu = sum(p d) / w``, ``b = sum(p |d - mu|) / w`` over the span; the span is then zeroed
      (whatever ``w`` is). A mode with ``w < eps`` is emitted as the empty slot ``(0, 0, 1)``.
      Broad low "floor" modes can therefore appear in later rounds.

    Deliberate deviations from the release (documented, tested):

    * Bin indices are int64, not uint8: the release wraps indices for D > 256.
    * A peak at bin D-1 yields its mode: when the argmax is bin D-1 (no edge right of it), the
      span runs from the nearest edge left of D-1 to D-1, so a distribution rising to the
      last bin gives one mode. The release finds no right edge there, emits an empty slot and,
      since nothing is zeroed, empty slots for all remaining rounds of that pixel.
    * The round count is per pixel: the release stops all pixels of an image once every
      pixel's remaining mass is <= eps; those missing rounds could only have given
      ``w <= eps`` modes, which are empty slots here (up to the measure-zero case
      ``w == eps`` exactly).
    * Float16/bfloat16 volumes are processed in float32 (float64 stays float64); the result is
      returned in the input's dtype. The input is never modified.

    Args:
        prob: Probability volume (non-negative, finite).
        eps: Threshold of the edge rule and of the empty-mode rule (``1e-3`` in the release).
        rounds: Number of extraction rounds (slots) per pixel (5 in the release).
        check_values: Check that ``prob`` is finite and non-negative (one device sync).

    Returns:
        Mode parameters ``(w, mu, b)`` in extraction order; mu in bins.

    Shape:
        - prob: (B, D, H, W)
        - output: (B, rounds, 3, H, W)
    """
    prob = check_volume("prob", prob, check_values=check_values)
    eps = float(check_number("eps", eps, minimum=0.0))
    rounds = int(check_number("rounds", rounds, minimum=1, integer=True))
    batch, num_bins, height, width = prob.shape
    cdtype = compute_dtype(prob.dtype)
    out = torch.empty(batch, rounds, 3, height, width, dtype=prob.dtype, device=prob.device)
    if out.numel() == 0:
        return out
    if device_schedule(prob.device):
        return _find_modes_device(prob, out, eps, rounds, cdtype)
    rows = rows_per_chunk(num_bins * width, CHUNK_ELEMENTS, height)
    for bi in range(batch):
        for h0, h1 in row_ranges(height, rows):
            chunk = prob[bi, :, h0:h1].reshape(num_bins, -1)
            res = _split_chunk(chunk, eps, rounds, cdtype)
            out[bi, :, :, h0:h1] = res.view(rounds, 3, h1 - h0, width).to(prob.dtype)
    return out



def _find_modes_device(
    prob: Tensor, out: Tensor, eps: float, rounds: int, dtype: torch.dtype
) -> Tensor:
    """:func:`official_find_modes` on the accelerator's schedule: chunks of the device budget
    (:data:`midas_loss.kernels.chunks.OFFICIAL_DEVICE_ELEMENTS`), the same results."""
    batch, num_bins, height, width = prob.shape
    budget = chunks.budget_for(prob.device, CHUNK_ELEMENTS, chunks.OFFICIAL_DEVICE_ELEMENTS)
    for bs, rs in chunks.chunk_slices(batch, height, num_bins * width, budget):
        part = prob[bs, :, rs]
        nb, _, nr, _ = part.shape
        table = split_tables(num_bins, nb * nr * width, dtype, prob.device)
        table[2].view(num_bins, nb, nr, width).copy_(part.transpose(0, 1))
        res = split_device(table, eps, rounds)
        out[bs, :, :, rs] = res.view(rounds, 3, nb, nr, width).permute(2, 0, 1, 3, 4)
    return out
