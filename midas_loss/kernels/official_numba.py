"""Compiled CPU kernel of the official preset's whole target (internal API; needs numba).

One fused pass computes what :func:`midas_loss.official.official_find_modes` (per member) and
:func:`midas_loss.official.official_cluster_modes` compute, with the same float operations in
the same order, in the compute dtype (float32 or float64):

* Mode split: the same edge map (``diff[d] < eps`` ... in the dtype), the same per-cell suffix
  sums accumulated from the cell's end towards its start (``s[d] = p[d] + s[d + 1]`` and
  ``s'[d] = d * p[d] + s'[d + 1]``), the same argmax rule (the leftmost cell holding the largest
  remaining value), the same boundary-bin corrections of ``w`` and of the moment, and the same
  closed form of ``b`` split at ``floor(mu)``. A round whose largest remaining value is ``<= 0``
  ends the pixel's split (the vectorized code's later rounds are then no-ops giving empty
  slots).
* Clustering: the member slots with ``w > 0`` and the label point, stably sorted by mu, the
  same inclusive link tests ``s[i+1] <= s[i] + radius`` / ``s[i-1] >= s[i] - radius`` in the
  dtype, the same seeds, and the chain sums accumulated over the sorted points in the fixed
  order of :func:`midas_loss.official.clustering.ordered_sum` (:func:`_cascade`).

Rows of pixels (B * H) run in parallel (``prange``). Per row, each member's bins are copied
into a pixel-major scratch array (reading the volume's rows contiguously) and split into the
row's member slots; then each pixel is clustered and its output slots written.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from .runtime import as_array, njit, run, typed_list
from .slots_numba import EMPTY_B, EMPTY_MU, EMPTY_W
from .values import _lower, _pixel_ok, _raise_invalid, _rows_valid

__all__ = ["official_target_numba"]

#: Side of the tiles in which the kernel transposes a row of a member (bins x pixels).
TILE = 16


@njit()
def _cascade(v, lo, hi, npts, lp, zero):  # pragma: no cover - compiled
    """Sum of ``v[lo..hi]`` (zero elsewhere in ``[0, npts)``) in the order of
    :func:`midas_loss.official.clustering.ordered_sum` (its four levels, runs of ``2 ** lp``);
    zero terms are skipped, which changes no sum (a partial sum started at +0 never is -0)."""
    step = 1 << lp
    mask = step - 1
    a0 = zero
    a1 = zero
    a2 = zero
    a3 = zero
    i = 0
    while i + step <= npts:
        for p in range(max(i, lo), min(i + step, hi + 1)):
            a0 += v[p]
        i += step
        a1 += a0
        a0 = zero
        if (i & (mask << lp)) == 0:
            a2 += a1
            a1 = zero
            if (i & (mask << (2 * lp))) == 0:
                a3 += a2
                a2 = zero
    for p in range(max(i, lo), hi + 1):
        a0 += v[p]
    return ((a0 + a1) + a2) + a3


@njit()
def _split_pixel(buf, j, nd, rounds, c, bins, s0, s2, cst, ckey, ckint, cflag,
                 pw, pmu, pb, base):  # pragma: no cover - compiled
    """Official mode split of pixel j's bins ``buf[j]`` into its slots ``base .. base + rounds``
    of ``pw``, ``pmu``, ``pb`` (W, slots). The arrays are indexed with ``j``, not passed as
    rows: each row view costs two atomic reference counts per pixel. Returns whether the bins
    pass the rule of :mod:`.values`.

    ``c`` holds the dtype's constants (eps, -eps, radius, label weight, label scale, label
    repeats, 0, 1, 2); ``cflag`` bit 1: the cell's first bin was removed, bit 2: the cell was
    removed.
    """
    eps = c[0]
    neps = c[1]
    zero = c[6]
    one = c[7]
    two = c[8]
    last = nd - 1
    # One forward scan: the edge map, the cells' starts cst[:ncell], their largest value
    # (ckey) and their largest value after the first bin (ckint; 0 for one-bin cells). A
    # maximum does not depend on the order it is taken in, so these equal the backward scan's.
    cst[0] = 0
    ncell = 1
    run_max = zero
    nxt = buf[j, 1] - buf[j, 0] if last > 0 else zero
    low = buf[j, 0]  # the value rule's running minimum and sum
    total = buf[j, 0] + buf[j, last] if last > 0 else buf[j, 0]
    for d in range(1, last):
        low = _lower(low, buf[j, d])
        total += buf[j, d]
        cur = nxt  # diff[d]
        nxt = buf[j, d + 1] - buf[j, d]  # diff[d + 1]
        if ((cur < eps) & (nxt > eps)) | ((cur < neps) & (nxt > neps)):
            start = cst[ncell - 1]
            ckint[ncell - 1] = run_max
            ckey[ncell - 1] = max(buf[j, start], run_max)
            cflag[ncell - 1] = 0
            cst[ncell] = d
            ncell += 1
            run_max = zero
        else:
            run_max = max(buf[j, d], run_max)
    if last > 0:
        run_max = max(buf[j, last], run_max)
    ckint[ncell - 1] = run_max
    ckey[ncell - 1] = max(buf[j, cst[ncell - 1]], run_max)
    cflag[ncell - 1] = 0
    k = 0
    while k < rounds:
        best = 0
        val = ckey[0]
        for ci in range(1, ncell):
            if ckey[ci] > val:
                val = ckey[ci]
                best = ci
        if not val > zero:
            break
        lo = cst[best]
        ext = best + 1 < ncell
        own_end = cst[best + 1] - 1 if ext else last
        hi = own_end + 1 if ext else own_end
        # the cell's suffix sums, from its end towards its start (as the vectorized scan)
        carry0 = buf[j, own_end]
        carry2 = bins[own_end] * buf[j, own_end]
        s0[own_end] = carry0
        s2[own_end] = carry2
        for d in range(own_end - 1, lo - 1, -1):
            carry0 = buf[j, d] + carry0
            carry2 = bins[d] * buf[j, d] + carry2
            s0[d] = carry0
            s2[d] = carry2
        p_lo = buf[j, lo] * (one if cflag[best] & 1 else zero)
        p_hi = buf[j, hi] * (one if ext and not cflag[best + 1] & 2 else zero)
        lo_f = bins[lo]
        hi_f = bins[hi]
        mass = (s0[lo] - p_lo) + p_hi
        moment = (s2[lo] - lo_f * p_lo) + hi_f * p_hi
        safe = mass if mass > zero else one
        mu = moment / safe
        t = min(max(int(np.floor(mu)), lo), hi)
        up = t + 1
        up_own = up <= own_end
        up_at = up if up_own else lo
        uo = one if up_own else zero
        hi_up = p_hi * (one if hi > t else zero)
        ps_up = s0[up_at] * uo + hi_up
        mom_up = s2[up_at] * uo + hi_f * hi_up
        b = (mu * (mass - two * ps_up) - (moment - two * mom_up)) / safe
        if b < zero:
            b = zero
        if mass >= eps:
            pw[j, base + k] = mass
            pmu[j, base + k] = mu
            pb[j, base + k] = b
        else:
            pw[j, base + k] = zero
            pmu[j, base + k] = zero
            pb[j, base + k] = one
        # remove the cell; its right neighbour loses its first bin
        ckey[best] = -one
        cflag[best] |= 2
        if ext:
            ckey[best + 1] = min(ckey[best + 1], ckint[best + 1])
            cflag[best + 1] |= 1
        k += 1
    for r in range(k, rounds):
        pw[j, base + r] = zero
        pmu[j, base + r] = zero
        pb[j, base + r] = one
    return _pixel_ok(_lower(low, buf[j, last]), total)


@njit()
def _cluster_pixel(pw, pmu, pb, jj, npts, label, c, min_pts, rounds, lp, sw, smu, sb, sm, sidx,
                   alive, linkr, linkl, tw, tmu, tb, res):  # pragma: no cover - compiled
    """Official clustering of pixel jj's member slots (``pw[jj]``, ...) and finite ``label``
    into ``res``."""
    radius = c[2]
    zero = c[6]
    one = c[7]
    num = npts - 1
    # valid points (members with w > 0, then the label), stably sorted by mu
    nv = 0
    for i in range(npts):
        if i < num:
            if not pw[jj, i] > zero:
                continue
            w, m, b, mult = pw[jj, i], pmu[jj, i], pb[jj, i], one
        else:
            w, m, b, mult = c[3], label, c[4], c[5]
        j = nv
        while j > 0 and smu[j - 1] > m:
            sw[j] = sw[j - 1]
            smu[j] = smu[j - 1]
            sb[j] = sb[j - 1]
            sm[j] = sm[j - 1]
            sidx[j] = sidx[j - 1]
            j -= 1
        sw[j] = w
        smu[j] = m
        sb[j] = b
        sm[j] = mult
        sidx[j] = i
        nv += 1
    for i in range(nv):
        alive[i] = True
        linkr[i] = i + 1 < nv and smu[i + 1] <= smu[i] + radius
        linkl[i] = i > 0 and smu[i - 1] >= smu[i] - radius
        tw[i] = sm[i] * sw[i]
        tmu[i] = sm[i] * smu[i]
        tb[i] = sm[i] * sb[i]
    k = 0
    while k < rounds:
        seed = -1
        top = zero
        for i in range(nv):
            if alive[i]:
                if seed < 0 or sw[i] > top or (sw[i] == top and sidx[i] < sidx[seed]):
                    seed = i
                    top = sw[i]
        if seed < 0:
            break
        hi = seed
        while linkr[hi]:
            hi += 1
        lo = seed
        while linkl[lo]:
            lo -= 1
        count = zero
        for i in range(lo, hi + 1):
            count += sm[i]
            if not alive[i]:
                tw[i] = zero
        if count >= min_pts:
            res[k, 0] = _cascade(tw, lo, hi, npts, lp, zero) / count
            res[k, 1] = _cascade(tmu, lo, hi, npts, lp, zero) / count
            res[k, 2] = _cascade(tb, lo, hi, npts, lp, zero) / count
        else:
            res[k, 0] = zero
            res[k, 1] = zero
            res[k, 2] = one
        for i in range(lo, hi + 1):
            alive[i] = False
        k += 1
    for r in range(k, rounds):
        res[r, 0] = zero
        res[r, 1] = zero
        res[r, 2] = one


@njit()
def _official_kernel(
    first, step, xs, disp, c, bins, split_rounds, cluster_rounds, min_pts, lp, out, check, valid
):  # pragma: no cover - compiled
    """The official target of rows ``first, first + step, ...`` into ``out``; with ``check``,
    ``valid[row]``: whether the row's values pass the rule of :mod:`.values` (tested by the
    split's scan of each pixel)."""
    nm = len(xs)
    x = xs[0]
    nb, nd, nh, nw = x.shape
    num = nm * split_rounds
    npts = num + 1
    # Scratch, allocated once per thread (see :func:`~.runtime.run`).
    buf = np.empty((nw, nd), x.dtype)
    s0 = np.empty(nd, x.dtype)
    s2 = np.empty(nd, x.dtype)
    ckint = np.empty(nd, x.dtype)
    cst = np.empty(nd, np.int64)
    ckey = np.empty(nd, x.dtype)
    cflag = np.empty(nd, np.uint8)
    pw = np.empty((nw, num), x.dtype)
    pmu = np.empty((nw, num), x.dtype)
    pb = np.empty((nw, num), x.dtype)
    sw = np.empty(npts, x.dtype)
    smu = np.empty(npts, x.dtype)
    sb = np.empty(npts, x.dtype)
    sm = np.empty(npts, x.dtype)
    sidx = np.empty(npts, np.int64)
    alive = np.empty(npts, np.bool_)
    linkr = np.empty(npts, np.bool_)
    linkl = np.empty(npts, np.bool_)
    tw = np.empty(npts, x.dtype)
    tmu = np.empty(npts, x.dtype)
    tb = np.empty(npts, x.dtype)
    res = np.empty((cluster_rounds, 3), x.dtype)
    for row in range(first, nb * nh, step):
        bi = row // nh
        h = row - bi * nh
        ok = True
        for m in range(nm):
            xm = xs[m][bi]
            # The row transposed to (W, D) in tiles of TILE x TILE: a tile's TILE lines of
            # ``buf`` stay in the L1 cache while TILE planes are written into them (one plane
            # at a time, every store went to another line: a third of the kernel's time).
            for d0 in range(0, nd, TILE):
                for j0 in range(0, nw, TILE):
                    for d in range(d0, min(d0 + TILE, nd)):
                        xr = xm[d, h, j0:]
                        for j in range(min(TILE, nw - j0)):
                            buf[j0 + j, d] = xr[j]
            for j in range(nw):
                ok &= _split_pixel(buf, j, nd, split_rounds, c, bins, s0, s2,
                                   cst, ckey, ckint, cflag, pw, pmu, pb, m * split_rounds)
        for j in range(nw):
            label = disp[bi, h, j]
            if np.isfinite(label):
                _cluster_pixel(pw, pmu, pb, j, npts, label, c, min_pts, cluster_rounds, lp,
                               sw, smu, sb, sm, sidx, alive, linkr, linkl, tw, tmu, tb, res)
                for k in range(cluster_rounds):
                    for ch in range(3):
                        out[bi, k, ch, h, j] = res[k, ch]
            else:
                for k in range(cluster_rounds):
                    out[bi, k, 0, h, j] = EMPTY_W
                    out[bi, k, 1, h, j] = EMPTY_MU
                    out[bi, k, 2, h, j] = EMPTY_B
        if check:
            valid[row] = ok


def official_target_numba(
    members: Sequence[Tensor],
    disp: Tensor,
    knobs: tuple[float, int, float, float, int, int],
    *,
    eps: float,
    split_rounds: int,
    sum_level_power: int,
    check: str | None = None,
) -> Tensor:
    """The official preset's target of stacked member volumes (validated by the caller; their
    values, when ``check`` names them, by the kernel as it reads them).

    Args:
        members: The members' probability volumes, of one dtype (float32 or float64), on the
            CPU (passed to the kernel as a typed list: no stacked copy).
        disp: Label disparity in bins (any floating dtype; cast to that of ``members``).
        knobs: The clustering's ``(radius, min_pts, label_weight, label_scale, label_repeats,
            rounds)``, as :class:`midas_loss.official.clustering.ClusterKnobs` holds them: the
            chain radius along mu, the smallest point count of a kept chain, the label
            point's weight and Laplace scale, how many times it counts, the clustering
            rounds (output slots).
        eps: Edge and empty-mode threshold of the split.
        split_rounds: Extraction rounds per member.
        sum_level_power: log2 of the run length of the chain sums
            (:func:`midas_loss.official.clustering.sum_level_power` of the point count).

    Returns:
        Fused mode parameters ``(w, mu, b)``, one slot per clustering round.

    Shape:
        - members: M x (B, D, H, W)
        - disp: (B, H, W)
        - output: (B, rounds, 3, H, W)
    """
    radius, min_pts, label_weight, label_scale, label_repeats, rounds = knobs
    nb, nd, nh, nw = members[0].shape
    dtype = members[0].dtype
    out = torch.empty(nb, rounds, 3, nh, nw, dtype=dtype)
    if out.numel() == 0:
        return out
    xs = typed_list([as_array(m.contiguous()) for m in members])
    lab = as_array(disp.to(dtype).contiguous())
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    consts = np.array(
        [eps, -eps, radius, label_weight, label_scale, float(label_repeats), 0.0, 1.0, 2.0],
        dtype=np_dtype,
    )
    bins = np.arange(nd, dtype=np_dtype)
    valid = _rows_valid(nb * nh, check)
    run(
        _official_kernel, nb * nh, xs, lab, consts, bins, int(split_rounds), int(rounds),
        int(min_pts), int(sum_level_power), as_array(out), check is not None, valid,
    )
    _raise_invalid(check, valid, members)
    return out
