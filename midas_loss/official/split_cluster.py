"""The ``preset="official"`` rules of MIDAS target construction (private implementation).

These functions reproduce what the authors' released code (xxxupeng/MIDAS at 98b5a0f,
``generation.py``: ``mode_split`` / ``mode_fit`` and ``mode_clustering``) computes, vectorized
over all pixels, for users who want the release's numbers. :class:`midas_loss.MidasTarget`
calls them when ``preset="official"``; the paper preset lives in ``modes.py`` and
``clustering.py``.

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
(``_CHUNK_ELEMENTS`` volume elements each), which bounds the working memory to about 10
chunk-sized arrays.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..core.checks import (
    check_disparity,
    check_finite,
    check_number,
    check_params,
    check_same_device,
    check_volume,
)

__all__: list[str] = []  # private module; the public names are re-exported by the package

# Row chunks hold at most this many volume elements (D * rows * W) per chunk, which bounds the
# working memory (about 10 chunk-sized arrays) independently of the image size; 8192 pixels
# at D = 192 keeps the per-round gathers in cache (measured: larger chunks are slower).
_CHUNK_ELEMENTS = 3 << 19


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for half types and float32, float64 for float64."""
    return torch.promote_types(dtype, torch.float32)


def _row_chunks(height: int, per_row: int) -> list[tuple[int, int]]:
    rows = max(1, _CHUNK_ELEMENTS // max(per_row, 1))
    return [(h0, min(h0 + rows, height)) for h0 in range(0, height, rows)]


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
        lo_f, hi_f = lo.to(dtype), hi.to(dtype)
        mass = ps_lo - p_lo + p_hi
        moment = qs_lo - lo_f * p_lo + hi_f * p_hi  # sum of d * p over the span
        safe = torch.where(mass > 0, mass, 1.0)
        mu = moment / safe
        # b = sum p |d - mu| splits at t = floor(mu): bins > t form the "upper" part
        t = torch.minimum(torch.maximum(torch.floor(mu).long(), lo), hi)
        up = t + 1
        up_own = up <= own_end
        up_at = torch.where(up_own, up, lo)
        hi_up = p_hi * (hi > t)
        ps_up = at(0, up_at) * up_own + hi_up
        mom_up = at(1, up_at) * up_own + hi_f * hi_up
        b = ((mu * (mass - 2.0 * ps_up) - (moment - 2.0 * mom_up)) / safe).clamp_min(0.0)

        keep = active & (mass >= eps)
        out[k, 0] = mass * keep
        out[k, 1] = mu * keep
        out[k, 2] = torch.where(keep, b, 1.0)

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
    rounds: int = 5,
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
    cdtype = _compute_dtype(prob.dtype)
    out = torch.empty(batch, rounds, 3, height, width, dtype=prob.dtype, device=prob.device)
    if out.numel() == 0:
        return out
    for bi in range(batch):
        for h0, h1 in _row_chunks(height, num_bins * width):
            chunk = prob[bi, :, h0:h1].reshape(num_bins, -1)
            res = _split_chunk(chunk, eps, rounds, cdtype)
            out[bi, :, :, h0:h1] = res.view(rounds, 3, h1 - h0, width).to(prob.dtype)
    return out


def _cluster_chunk(
    w: Tensor,
    mu: Tensor,
    b: Tensor,
    label: Tensor,
    *,
    radius: float,
    min_pts: int,
    label_weight: float,
    label_scale: float,
    label_repeats: int,
    rounds: int,
) -> Tensor:
    """Official clustering of member points (N, n) and labels (n,); returns (rounds, 3, n)."""
    num, n = w.shape
    dtype, device = w.dtype, w.device
    npts = num + 1
    label_ok = torch.isfinite(label)
    full = torch.full((1, n), 1.0, dtype=dtype, device=device)
    weights = torch.cat([w, full * label_weight])
    scales = torch.cat([b, full * label_scale])
    locs = torch.cat([mu, torch.where(label_ok, label, 0.0).unsqueeze(0)])
    mult = torch.cat([torch.ones(num, n, dtype=dtype, device=device), full * float(label_repeats)])
    valid = torch.cat([w > 0, label_ok.unsqueeze(0)])
    sort_key = torch.where(valid, locs, torch.inf)
    s, order = torch.sort(sort_key, dim=0, stable=True)
    ws = weights.gather(0, order)
    bs = scales.gather(0, order)
    ms = mult.gather(0, order)
    vs = valid.gather(0, order)
    locs_s = torch.where(vs, s, 0.0)
    # links between sorted neighbours, as the release's interval growth tests them: growing
    # right from a, b joins when b <= a + r; growing left from b, a joins when a >= b - r.
    # link_r[i]: point i links to point i+1; link_l[i]: point i links to point i-1.
    link_r = torch.zeros(npts, n, dtype=torch.bool, device=device)
    link_l = torch.zeros(npts, n, dtype=torch.bool, device=device)
    if npts > 1:
        both = vs[:-1] & vs[1:]
        link_r[:-1] = both & (s[1:] <= s[:-1] + radius)
        link_l[1:] = both & (s[:-1] >= s[1:] - radius)
    pos = torch.arange(npts, device=device).unsqueeze(1)
    alive = vs.clone()
    out = torch.empty(rounds, 3, n, dtype=dtype, device=device)
    for k in range(rounds):
        cand_w = torch.where(alive, ws, -torch.inf)
        top = cand_w.amax(0)
        has = alive.any(0)
        cand = alive & (ws == top)
        seed = torch.where(cand, order, npts).argmin(0)  # first original index among ties
        hi = torch.where(~link_r & (pos >= seed), pos, npts - 1).amin(0)
        lo = torch.where(~link_l & (pos <= seed), pos, 0).amax(0)
        chain = (pos >= lo) & (pos <= hi) & has
        cm = ms * chain
        count = cm.sum(0)
        safe = torch.where(count > 0, count, 1.0)
        ok = has & (count >= min_pts)
        out[k, 0] = torch.where(ok, (cm * ws * alive).sum(0) / safe, 0.0)
        out[k, 1] = torch.where(ok, (cm * locs_s).sum(0) / safe, 0.0)
        out[k, 2] = torch.where(ok, (cm * bs).sum(0) / safe, 1.0)
        alive = alive & ~chain
    empty = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=device).view(1, 3, 1)
    return torch.where(label_ok.view(1, 1, n), out, empty)


def official_cluster_modes(
    modes: Tensor,
    disp: Tensor,
    *,
    radius: float = 3.0,
    min_pts: int = 2,
    label_weight: float = 1.0,
    label_scale: float = 0.8,
    label_repeats: int = 3,
    rounds: int = 5,
    check_values: bool = True,
) -> Tensor:
    """Fuse the members' modes and the label with the release's greedy clustering (official).

    Rules (xxxupeng/MIDAS ``generation.py``, ``mode_clustering``, with the label point
    ``(label_weight, disp, label_scale)`` appended ``label_repeats`` times, as the release's
    generation loop does):

    * The points are every member slot with ``w > 0`` plus the label point, which counts
      ``label_repeats`` times in counts and means (so it always reaches ``min_pts`` when
      ``label_repeats >= min_pts``).
    * Exactly ``rounds`` rounds per pixel. Each round seeds at the remaining point with the
      largest ``w`` (first point in input order on ties: member slots in order, then the
      label), takes its single-linkage chain along mu (neighbours at distance ``<= radius``;
      the same set as DBSCAN with ``min_pts = 2``), writes the mean ``(w, mu, b)`` of the chain
      if it has ``>= min_pts`` points (else the empty slot ``(0, 0, 1)``; a rejected chain
      still uses up its slot) and removes the chain. As in the release, chains are grown over
      all points, removed ones included (their weight then counts as 0 in the mean); in exact
      arithmetic a chain never reaches removed points, the rule only fixes the rounding cases.
    * The label cluster is normally slot 0 (the label has the largest weight); its mu is the
      fused mean, NOT reset to the label (the release corrects slot 0 at training time, see
      :func:`midas_loss.presets.official_label_correction`).
    * Pixels whose ``disp`` is not finite get empty slots only: the release's NaN label makes
      every round's chain empty (its inf label gives garbage); ours is the clean version of
      that. Finite labels outside ``[0, D)`` are clustered like any other (the release does;
      training masks those pixels).

    Deliberate deviations from the release (documented, tested):

    * Empty slots (``w = 0``) never join clusters: the release lets its ``(0, 0, 1)``
      placeholders at mu = 0 join any chain reaching mu <= radius, which lowers the chain's
      mean w and mu and raises its b.
    * No sentinels in the chain growth: the release takes the chain's lower end as
      ``min(mu, 192)`` and its upper end as ``max(mu, 0)`` over all points, which merges
      clusters lying above 192 (or below 0) with points near 192 (or 0).
    * Exhausted rounds (no point left) give the empty slot ``(0, 0, 1)``; the release writes a
      weightless ``(0, mu, b)`` copy of an earlier chain there (same rendered target), and
      stops all pixels of an image once no pixel has a point with ``w >= 1e-3`` left (shorter
      output).
    * Inputs are never modified (the release zeroes the weights of its input in place).
      Half-precision inputs are processed in float32; the output has the dtype of ``modes``.

    Args:
        modes: The members' mode slots concatenated along dim 1 (empty slots allowed).
        disp: Label disparity in bins.
        radius: Chain radius along mu, inclusive (3 in the release).
        min_pts: Smallest point count of a kept chain, label copies included (2).
        label_weight: Weight of the label point (1).
        label_scale: Laplace scale of the label point (0.8).
        label_repeats: How many times the label point is counted (3).
        rounds: Number of clustering rounds (output slots) (5).
        check_values: Check that ``modes`` is finite (one device sync).

    Returns:
        Fused mode parameters, one slot per round.

    Shape:
        - modes: (B, N, 3, H, W)
        - disp: (B, H, W)
        - output: (B, rounds, 3, H, W)
    """
    modes = check_params("modes", modes)
    batch, num, _, height, width = modes.shape
    disp = check_disparity("disp", disp, batch, height, width)
    check_same_device(("modes", "disp"), (modes, disp))
    if check_values:
        check_finite("modes", modes)
    radius = float(check_number("radius", radius, minimum=0.0))
    min_pts = int(check_number("min_pts", min_pts, minimum=1, integer=True))
    label_weight = float(check_number("label_weight", label_weight, minimum=0.0, strict_min=True))
    label_scale = float(check_number("label_scale", label_scale, minimum=0.0, strict_min=True))
    label_repeats = int(check_number("label_repeats", label_repeats, minimum=1, integer=True))
    rounds = int(check_number("rounds", rounds, minimum=1, integer=True))
    cdtype = _compute_dtype(modes.dtype)
    out = torch.empty(batch, rounds, 3, height, width, dtype=modes.dtype, device=modes.device)
    if out.numel() == 0:
        return out
    for bi in range(batch):
        for h0, h1 in _row_chunks(height, 8 * (num + 1) * width):
            part = modes[bi, :, :, h0:h1].to(cdtype)
            w, mu, b = (part[:, c].reshape(num, (h1 - h0) * width) for c in range(3))
            label = disp[bi, h0:h1].reshape(-1).to(cdtype)
            res = _cluster_chunk(
                w,
                mu,
                b,
                label,
                radius=radius,
                min_pts=min_pts,
                label_weight=label_weight,
                label_scale=label_scale,
                label_repeats=label_repeats,
                rounds=rounds,
            )
            out[bi, :, :, h0:h1] = res.view(rounds, 3, h1 - h0, width).to(modes.dtype)
    return out
