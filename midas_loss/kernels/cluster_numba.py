"""Compiled CPU kernel for :func:`midas_loss.cluster_modes` (internal API; needs numba).

Same result as the vectorized torch code in :mod:`midas_loss.clustering`, bit for bit: the
same neighbourhood tests in the compute dtype, the same stable order of the points (mu, then
point index), the cluster sums accumulated in sorted-point order as ``scatter_add`` does, and the
clusters ranked by their total weight rounded to float32 (ties: the cluster lying lower in mu).

Per pixel the valid points are gathered into scratch and sorted by mu (counting sort into
buckets, then insertion sort within them); linear passes find the core points, clusters,
border points and sums. Rows (B * H) run in parallel, each thread with its own scratch
(:func:`_cluster_scratch`), copying the points of 32 pixels at a time into a contiguous block
and writing whole output rows. The scratch and the per-pixel steps (:func:`_label_and_cluster`,
and the slot writers of :mod:`.slots_numba`) are shared with the fused kernel
(:mod:`.target_numba`).

Without ``max_clusters``, K' (the largest cluster count of any pixel) is known only after
clustering: the first pass writes ``FIRST_SLOTS`` slots and every pixel's count, then only the
pixels with more clusters are clustered again with all K' slots (extra memory: ``FIRST_SLOTS``
slots plus the output).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .runtime import as_array, njit, run, scalar
from .slots_numba import _store_pixel, _store_row, widen_slots

__all__ = ["FIRST_SLOTS", "GATHER_BLOCK", "cluster_numba"]

#: Slots of the first pass without ``max_clusters``; pixels copied together into scratch.
FIRST_SLOTS, GATHER_BLOCK = 16, 32


@njit()
def _bucket(mu, scale, n_buckets):  # pragma: no cover - compiled
    """Bucket ``clamp(floor(mu * scale), 0, n_buckets - 1)``: monotone in mu."""
    t = np.float64(mu) * scale
    if t >= n_buckets - 1:
        return n_buckets - 1
    if t > 0:
        return int(t)
    return 0


@njit()
def _sort_points(mu, bucket, n, start, n_buckets, s, sp):  # pragma: no cover - compiled
    """Stable sort of ``mu[:n]`` into ``s`` (each point's position in ``sp``): a counting sort
    by :func:`_bucket` (``bucket``; ``start[c + 1]`` is bucket c's size; monotone in mu), then
    an insertion sort within buckets."""
    for c in range(n_buckets):
        start[c + 1] += start[c]
    for i in range(n):
        pos = start[bucket[i]]
        start[bucket[i]] = pos + 1
        s[pos] = mu[i]
        sp[pos] = i
    for i in range(1, n):
        v = s[i]
        vi = sp[i]
        j = i
        while j > 0 and s[j - 1] > v:
            s[j] = s[j - 1]
            sp[j] = sp[j - 1]
            j -= 1
        s[j] = v
        sp[j] = vi


@njit(inline="always")
def _gap(a, b):  # pragma: no cover - compiled
    """``b - a`` in float64: exact for float32 points (and the torch code's float64 gaps), so
    that a gap of exactly ``radius`` is never rounded across it."""
    return np.float64(b) - np.float64(a)


@njit()
def _chain_clusters(s, sp, n, radius, min_pts, drop_noise, gw, gb, cnt, tw, tmu, tb):  # pragma: no cover
    """``min_pts <= 2``: clusters are the runs of sorted points with gaps <= radius (every
    point with a neighbour is a core point, there are no border points), so each cluster is
    contiguous in sorted order and is summed in registers. Returns (number of clusters, the
    label point's cluster)."""
    nc = 0
    label_c = 0
    size = 0
    acc_w = s[0] - s[0]  # a zero of the compute dtype (sums stay in that dtype)
    acc_mu = acc_w
    acc_b = acc_w
    for i in range(n):
        joins = i > 0 and _gap(s[i - 1], s[i]) <= radius
        pos = sp[i]
        if min_pts <= 1 or joins or (i + 1 < n and _gap(s[i], s[i + 1]) <= radius):
            opens = not joins  # a core point more than radius above the previous point
        elif pos == n - 1 or not drop_noise:
            opens = True  # the label point or kept noise: a cluster of its own
        else:
            continue  # noise
        if opens:
            if nc > 0:
                cnt[nc - 1] = size
                tw[nc - 1] = acc_w
                tmu[nc - 1] = acc_mu
                tb[nc - 1] = acc_b
            nc += 1
            size = 1
            acc_w = gw[pos]
            acc_mu = s[i]
            acc_b = gb[pos]
        else:
            size += 1
            acc_w += gw[pos]
            acc_mu += s[i]
            acc_b += gb[pos]
        if pos == n - 1:
            label_c = nc - 1
    if nc > 0:
        cnt[nc - 1] = size
        tw[nc - 1] = acc_w
        tmu[nc - 1] = acc_mu
        tb[nc - 1] = acc_b
    return nc, label_c


@njit()
def _dbscan_clusters(
    s, sp, n, radius, min_pts, drop_noise, gw, gb, cnt, tw, tmu, tb, kind, cid, right, has_left, seed
):  # pragma: no cover - compiled
    """``min_pts > 2``: DBSCAN with border points on the sorted points, following the torch
    code's tests step by step; returns what :func:`_chain_clusters` returns. ``kind``, ``cid``,
    ``right``, ``has_left``, ``seed`` are scratch."""
    # Core points: at least min_pts points within [s - radius, s + radius] (both ends in
    # float64, as the torch code's searchsorted has them).
    lo = 0
    hi = 0
    for i in range(n):
        low = np.float64(s[i]) - radius
        high = np.float64(s[i]) + radius
        while np.float64(s[lo]) < low:
            lo += 1
        while hi < n and np.float64(s[hi]) <= high:
            hi += 1
        kind[i] = 1 if hi - lo >= min_pts else 0  # 0 noise, 1 core, 2 border, 3 singleton
    # Clusters of the cores: a cluster starts at a core more than radius above the previous
    # core. Non-core points note the cluster of the previous core and whether it is in reach.
    nc = 0
    have_prev = False
    prev = s[0]
    for i in range(n):
        if kind[i] == 1:
            if not have_prev or _gap(prev, s[i]) > radius:
                seed[nc] = sp[i]
                nc += 1
            elif sp[i] < seed[nc - 1]:
                seed[nc - 1] = sp[i]
            cid[i] = nc - 1
            have_prev = True
            prev = s[i]
        else:
            has_left[i] = have_prev and _gap(prev, s[i]) <= radius
            cid[i] = nc - 1
            right[i] = -1
    # Non-core points within reach of the next core on the right.
    have_next = False
    nxt = s[0]
    nxt_id = 0
    for i in range(n - 1, -1, -1):
        if kind[i] == 1:
            have_next = True
            nxt = s[i]
            nxt_id = cid[i]
        elif have_next and _gap(s[i], nxt) <= radius:
            right[i] = nxt_id
    # Border points join the reachable cluster whose first core in point order comes first
    # (scikit-learn's expansion order); singletons open clusters and shift the later ones.
    shift = 0
    for i in range(n):
        if kind[i] == 1:
            cid[i] += shift
            continue
        near_right = right[i] >= 0
        if has_left[i] or near_right:
            kind[i] = 2
            if near_right and (not has_left[i] or seed[right[i]] < seed[cid[i]]):
                cid[i] = right[i] + shift
            else:
                cid[i] += shift
        elif sp[i] == n - 1 or not drop_noise:
            kind[i] = 3
            shift += 1
            cid[i] += shift
    nc += shift
    # Sums in sorted order.
    for c in range(nc):
        cnt[c] = 0
        tw[c] = 0
        tmu[c] = 0
        tb[c] = 0
    label_c = 0
    for i in range(n):
        if kind[i] == 0:
            continue
        c = cid[i]
        pos = sp[i]
        if pos == n - 1:
            label_c = c
        cnt[c] += 1
        tw[c] += gw[pos]
        tmu[c] += s[i]
        tb[c] += gb[pos]
    return nc, label_c


@njit(inline="always")
def _cluster_scratch(p, like):  # pragma: no cover - compiled
    """One thread's scratch for clustering at most ``p`` points of the dtype of the array
    ``like``. What the kernels use, first: ``gw``, ``gmu``, ``gb`` (a pixel's gathered points),
    ``order`` (its clusters in output order), ``cnt``, ``tw``, ``tmu``, ``tb`` (their sizes and
    sums); then the clustering's own: ``bucket``, ``start``, ``s`` (sorted mu), ``sp`` (the
    gathered position of each sorted point), DBSCAN's ``kind``, ``cid``, ``right``,
    ``has_left``, ``seed``, and the ranking ``key``."""
    dt = like.dtype
    return (
        np.empty(p, dt), np.empty(p, dt), np.empty(p, dt), np.empty(p, np.int64),
        np.empty(p, dt), np.empty(p, dt), np.empty(p, dt), np.empty(p, dt),
        np.empty(p, np.int32), np.empty(2 * p + 1, np.int32), np.empty(p, dt), np.empty(p, np.int32),
        np.empty(p, np.int8), np.empty(p, np.int64), np.empty(p, np.int64), np.empty(p, np.bool_),
        np.empty(p, np.int64), np.empty(p, np.float32),
    )


@njit(inline="always")
def _cluster_pixel(n, num_bins, radius, min_pts, drop_noise, scratch):  # pragma: no cover - compiled
    """Sort, cluster and rank one pixel's ``n`` gathered points (valid member points, the label
    point last; ``scratch`` from :func:`_cluster_scratch`). Returns (number of clusters, the
    label point's cluster); ``order[:nc]`` then holds the clusters in output order, ``cnt``,
    ``tw``, ``tmu``, ``tb`` their sizes and sums."""
    gw, gmu, gb, order, cnt, tw, tmu, tb, bucket, start, s, sp, kind, cid, right, has_left, seed, key = scratch
    n_buckets = 2 * n  # buckets of the sort, over [0, num_bins)
    scale = n_buckets / np.float64(num_bins)
    for c in range(n_buckets + 1):
        start[c] = 0
    for i in range(n):
        c = _bucket(gmu[i], scale, n_buckets)
        bucket[i] = c
        start[c + 1] += 1
    _sort_points(gmu, bucket, n, start, n_buckets, s, sp)
    if min_pts <= 2:
        nc, label_c = _chain_clusters(s, sp, n, radius, min_pts, drop_noise, gw, gb, cnt, tw, tmu, tb)
    else:
        nc, label_c = _dbscan_clusters(
            s, sp, n, radius, min_pts, drop_noise, gw, gb, cnt, tw, tmu, tb, kind, cid, right, has_left, seed,
        )
    # Rank: the label cluster first, then by total weight rounded to float32, ties to the
    # cluster lower in mu (stable insertion).
    for c in range(nc):
        key[c] = np.float32(np.inf) if c == label_c else np.float32(tw[c])
        j = c
        while j > 0 and key[order[j - 1]] < key[c]:
            order[j] = order[j - 1]
            j -= 1
        order[j] = c
    return nc, label_c


@njit(inline="always")
def _label_ok(lab, num_bins):  # pragma: no cover - compiled
    """:func:`midas_loss.core.masks.valid_disparity` with ``allow_zero=True``, for one label."""
    return np.isfinite(lab) and lab >= 0 and lab < num_bins


@njit(inline="always")
def _gather_points(src, count, j, n, scratch):  # pragma: no cover - compiled
    """Append the points ``src[:count, :, j]`` with ``w > 0`` and a finite mu to a pixel's
    ``n`` member points (``scratch``'s first three arrays); returns the new count."""
    gw, gmu, gb = scratch[:3]
    for k in range(count):
        wk = src[k, 0, j]
        mk = src[k, 1, j]
        if wk > 0 and np.isfinite(mk):
            gw[n] = wk
            gmu[n] = mk
            gb[n] = src[k, 2, j]
            n += 1
    return n


@njit(inline="always")
def _label_and_cluster(
    n, lab, label_weight, label_scale, num_bins, radius, min_pts, drop_noise, scratch
):  # pragma: no cover - compiled
    """Append the label point to a pixel's ``n`` member points, then :func:`_cluster_pixel`."""
    gw, gmu, gb = scratch[:3]
    gw[n] = label_weight  # the label point comes last
    gmu[n] = lab
    gb[n] = label_scale
    return _cluster_pixel(n + 1, num_bins, radius, min_pts, drop_noise, scratch)


@njit()
def _cluster_kernel(
    first, step, pts, label, num_bins, radius, min_pts, label_weight, label_scale, drop_noise, redo_above, out, counts
):  # pragma: no cover - compiled (numba does not report coverage)
    """Cluster every pixel of ``pts`` (B, N, 3, H, W) with labels ``label`` (B, H, W).

    Writes the first ``out.shape[1]`` ranked clusters into ``out``, empty slots (0, 0, 1)
    after them. ``redo_above < 0``: every pixel, and its cluster count goes to ``counts``;
    otherwise only the pixels whose ``counts`` exceed ``redo_above`` (``counts`` is read).
    """
    n_batch, n_pts, _, height, width = pts.shape
    k_out = out.shape[1]
    p = n_pts + 1
    # Scratch, allocated once per thread (see :func:`~.runtime.run`).
    scratch = _cluster_scratch(p, pts)
    order, cnt, tw, tmu, tb = scratch[3:8]  # what this kernel uses itself
    res = np.empty((k_out, 3, width), dtype=pts.dtype)  # the row's output
    # The points of GATHER_BLOCK pixels at a time, contiguous: the modes' stride along N
    # and the channels is H * W, which maps one pixel's points onto one cache set.
    blk = np.empty((n_pts, 3, GATHER_BLOCK), dtype=pts.dtype)
    for row in range(first, n_batch * height, step):
        b = row // height
        y = row - b * height
        for x in range(width):
            j0 = x % GATHER_BLOCK
            if j0 == 0:
                nj = min(GATHER_BLOCK, width - x)
                for k in range(n_pts):
                    for ch in range(3):
                        for jj in range(nj):
                            blk[k, ch, jj] = pts[b, k, ch, y, x + jj]
            if redo_above >= 0 and counts[b, y, x] <= redo_above:
                continue
            lab = label[b, y, x]
            nc = 0
            label_c = 0
            if _label_ok(lab, num_bins):
                n = _gather_points(blk, n_pts, j0, 0, scratch)
                nc, label_c = _label_and_cluster(
                    n, lab, label_weight, label_scale, num_bins, radius, min_pts, drop_noise, scratch
                )
            _store_pixel(out, res, counts, b, y, x, k_out, nc, label_c, lab, order, cnt, tw, tmu, tb, redo_above)
        _store_row(out, res, b, y, k_out, redo_above)


def option_scalars(options: dict, dt: torch.dtype) -> tuple:
    """The kernels' clustering arguments ``radius, min_pts, label_weight, label_scale,
    drop_noise`` from :func:`midas_loss.clustering.cluster_options`, typed for the compute
    dtype ``dt`` (internal API)."""
    return (
        np.float64(options["radius"]), int(options["min_pts"]), scalar(options["label_weight"], dt),
        scalar(options["label_scale"], dt), bool(options["drop_noise"]),
    )


def cluster_numba(pts: Tensor, label: Tensor, num_bins: int, options: dict) -> Tensor:
    """:func:`midas_loss.cluster_modes` with the compiled kernel on validated CPU inputs;
    ``options``: :func:`midas_loss.clustering.cluster_options`.

    ``pts`` and ``label`` must be float32 or float64 CPU tensors; they are converted to the
    compute dtype (that of ``pts``) and made contiguous here, so the kernel is compiled once per
    dtype.

    Shape:
        - pts: (B, N, 3, H, W)
        - label: (B, H, W)
        - output: (B, K', 3, H, W), K' = ``max_clusters`` or the largest cluster count.
    """
    dt = pts.dtype
    b_, n, _, h, w = pts.shape
    pts_a = as_array(pts.contiguous())
    label_a = as_array(label.to(dt).contiguous())
    max_clusters = options["max_clusters"]
    slots = max_clusters if max_clusters is not None else min(FIRST_SLOTS, n + 1)
    counts = np.zeros((b_, h, w), dtype=np.int64)
    out = torch.empty(b_, slots, 3, h, w, dtype=dt)
    scalars = (scalar(num_bins, dt), *option_scalars(options, dt))
    run(_cluster_kernel, b_ * h, pts_a, label_a, *scalars, -1, as_array(out), counts)
    full, more = widen_slots(out, counts, fixed=max_clusters is not None)
    if not more:
        return full
    del out
    # Some pixels have more clusters than the first pass kept: cluster them again.
    run(_cluster_kernel, b_ * h, pts_a, label_a, *scalars, slots, as_array(full), counts)
    return full
