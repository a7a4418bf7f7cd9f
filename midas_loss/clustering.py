"""Fusion of the ensemble's modes with the label: 1-D DBSCAN along mu, then cluster means.

Per pixel, the points are every member mode with weight > 0 plus the *label point*
(w = ``label_weight``, mu = label disparity, b = ``label_scale``). DBSCAN runs along mu with
scikit-learn's semantics:

* a point's neighbourhood is every point with ``|mu_j - mu_i| <= radius``, itself included;
* a *core* point has at least ``min_pts`` points in its neighbourhood;
* clusters are the connected groups of core points (two cores are connected when they are
  neighbours), plus *border* points: non-core points within ``radius`` of a core. A border
  point next to two clusters joins the one scikit-learn would give it: the cluster whose
  lowest-indexed core comes first in point order (member 0's modes, member 1's, ..., the label
  point last);
* everything else is noise.

Noise is dropped, except the label point, which always forms a cluster (alone if it is noise).
Each cluster is fused into the mean of its members' (w, mu, b); the label cluster's mu is then
set to the label. The output holds the label cluster in slot 0 and the other clusters by
descending total weight (ties: smaller mu first).

Vectorized: sort the points' mu per pixel, count neighbourhoods with ``searchsorted``, find
cluster starts among the cores with a running maximum, number clusters with a cumulative sum
and fuse with ``scatter_add``. No per-pixel loops. On float32/float64 CPU tensors with numba
installed, ``backend="auto"`` runs a compiled per-pixel kernel instead
(:mod:`midas_loss.kernels.cluster_numba`; faster and with less extra memory, see
``benchmarks/cluster_table.py``), which gives the same result bit for bit.

With ``min_pts <= 2`` (the paper's 2) every point with a neighbour is a core point, so the
clusters are the runs of sorted points whose consecutive gaps are ``<= radius`` and no
neighbourhood is counted. For larger ``min_pts`` the neighbourhood test is evaluated as
``mu_j <= mu_i + radius`` on the sorted values. Both tests run in float64: for float32 points
a gap is then exact, and the consecutive-gap test is scikit-learn's distance bit for bit; the
``min_pts > 2`` test can differ from it only when ``|mu_j - mu_i|`` is within one float64
rounding error of ``radius``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .core.checks import check_disparity, check_number, check_optional_int, check_params
from .core.masks import valid_disparity
from .core.slots import EMPTY_SLOT, empty_params, pad_slots
from .kernels import chunks
from .kernels.runtime import Backend, use_numba
from .kernels.scan import (
    pack_order_key,
    running_max,
    running_min_reversed,
    unpack_order_index,
)

__all__ = ["cluster_modes", "cluster_options", "stack_row_parts"]

def _as_points(modes: Tensor | Sequence[Tensor]) -> Tensor:
    if isinstance(modes, Tensor):
        return check_params("modes", modes)
    if not isinstance(modes, Sequence) or isinstance(modes, (str, bytes)) or not modes:
        raise TypeError(
            "modes: expected a (B, N, 3, H, W) tensor or a non-empty sequence of "
            f"(B, K, 3, H, W) tensors, got {type(modes).__name__}"
        )
    parts = [check_params(f"modes[{i}]", m) for i, m in enumerate(modes)]
    ref = parts[0].shape
    for i, m in enumerate(parts[1:], start=1):
        if (m.shape[0], *m.shape[2:]) != (ref[0], *ref[2:]):
            raise ValueError(
                f"modes[{i}]: expected (B, K, 3, H, W) with B, H, W = {ref[0]}, {ref[3]}, {ref[4]} "
                f"as modes[0], got shape {tuple(m.shape)}"
            )
    return torch.cat(parts, dim=1)


def cluster_modes(
    modes: Tensor | Sequence[Tensor],
    disp: Tensor,
    num_bins: int,
    *,
    radius: float = 3.0,
    min_pts: int = 2,
    label_weight: float = 1.0,
    label_scale: float = 0.8,
    max_clusters: int | None = None,
    drop_noise: bool = True,
    backend: Backend = "auto",
) -> Tensor:
    """Cluster the ensemble's modes together with the label point and fuse each cluster.

    Args:
        modes: All members' modes, concatenated along K (or a sequence of per-member tensors,
            concatenated here). Slots with w <= 0 are unused and never join a cluster.
        disp: Ground-truth disparity in bins. Pixels whose label is not finite or outside
            ``[0, num_bins)`` get no target (w = 0 in every slot).
        num_bins: Number of disparity bins D of the volumes the modes came from.
        radius: DBSCAN neighbourhood radius along mu (bins).
        min_pts: DBSCAN minimum neighbourhood size, the point itself included.
        label_weight: Weight of the label point.
        label_scale: Laplace scale b of the label point.
        max_clusters: Keep at most this many clusters (the label cluster is never dropped);
            the output then has exactly this many slots. ``None``: as many as the busiest pixel
            needs.
        drop_noise: Drop DBSCAN noise (the paper's biased-knowledge filtering). ``False``
            keeps every noise point as a cluster of its own (the ablation without filtering).
        backend: ``"torch"``: the vectorized tensor code (any device and dtype). ``"numba"``:
            the compiled CPU kernel (float32/float64 CPU tensors; needs numba, ``pip install
            "midas-loss[fast]"``), same result bit for bit, several times faster and without
            the torch code's large temporaries; it does not track gradients. ``"auto"``:
            ``"numba"`` where it applies, else ``"torch"``.

    Returns:
        Fused parameters (w, mu, b), label cluster in slot 0, unused slots (0, 0, 1); dtype
        float32 for half-precision input, else the input's.

    Shape:
        - modes: (B, N, 3, H, W), N = M * K
        - disp: (B, H, W)
        - output: (B, K', 3, H, W)
    """
    pts = _as_points(modes)
    b_, _, _, h, w = pts.shape
    disp = check_disparity("disp", disp, b_, h, w)
    num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    check_number("radius", radius, minimum=0.0)
    min_pts = int(check_number("min_pts", min_pts, minimum=1, integer=True))
    check_number("label_weight", label_weight, minimum=0.0, strict_min=True)
    check_number("label_scale", label_scale, minimum=0.0, strict_min=True)
    max_clusters = check_optional_int("max_clusters", max_clusters, minimum=1)
    if disp.device != pts.device:
        raise ValueError(f"disp: expected device {pts.device} (that of modes), got {disp.device}")

    dt = torch.promote_types(pts.dtype, torch.float32)
    options = cluster_options(radius, min_pts, label_weight, label_scale, max_clusters, drop_noise)
    if use_numba(backend, pts, disp):
        from .kernels.cluster_numba import cluster_numba

        return cluster_numba(pts.to(dt), disp.to(dt), num_bins, options)
    return _cluster_torch(pts, disp, num_bins, options, dt)


def cluster_options(
    radius: float,
    min_pts: int,
    label_weight: float,
    label_scale: float,
    max_clusters: int | None,
    drop_noise: bool,
) -> dict:
    """The clustering's options as both back-ends take them (validated arguments)."""
    return {
        # The neighbourhood tests run in float64. A radius of inf would break the strict
        # "gap > radius" test that opens the first cluster: any finite gap is within the
        # largest finite value, so that is the same neighbourhood.
        "radius": min(float(radius), float(torch.finfo(torch.float64).max)),
        "min_pts": int(min_pts),
        "label_weight": label_weight,
        "label_scale": label_scale,
        "max_clusters": max_clusters,
        "drop_noise": bool(drop_noise),
    }


def _cluster_torch(pts: Tensor, disp: Tensor, num_bins: int, options: dict, dt: torch.dtype) -> Tensor:
    """The vectorized clustering of validated inputs, in the compute dtype ``dt``, in row
    chunks of at most :data:`~midas_loss.kernels.chunks.CLUSTER_POINTS` point-pixels
    (:data:`~midas_loss.kernels.chunks.CLUSTER_DEVICE_POINTS` on the accelerator's schedule).

    Shape:
        - pts: (B, N, 3, H, W)
        - disp: (B, H, W)
        - output: (B, K', 3, H, W)
    """
    b_, n, _, h, w = pts.shape
    budget = chunks.budget_for(pts.device, chunks.CLUSTER_POINTS, chunks.CLUSTER_DEVICE_POINTS)
    rows = chunks.rows_per_chunk(b_ * (n + 1) * w, budget, h)
    parts = [
        _cluster_rows(pts[..., r0:r1, :].to(dt), disp[:, r0:r1].to(dt), num_bins, options)
        for r0, r1 in chunks.row_ranges(h, rows)
    ]
    return stack_row_parts(parts, options["max_clusters"], (b_, h, w), dt, pts.device)


def stack_row_parts(
    parts: list[Tensor], k_out: int | None, shape: tuple[int, int, int], dtype: torch.dtype, device: torch.device
) -> Tensor:
    """Row chunks' parameters (B, K_i, 3, h_i, W) as one (B, K, 3, H, W) tensor, K = ``k_out``
    or the largest K_i, the slots a chunk lacks empty (0, 0, 1)."""
    b_, h, w = shape
    k = k_out if k_out is not None else max((q.shape[1] for q in parts), default=0)
    if len(parts) == 1 and parts[0].shape[1] == k:
        return parts[0]
    out = empty_params(b_, k, h, w, dtype=dtype, device=device)
    r0 = 0
    for q in parts:
        out[:, : q.shape[1], :, r0 : r0 + q.shape[3]] = q
        r0 += q.shape[3]
    return out


def _cluster_rows(pts: Tensor, label: Tensor, num_bins: int, options: dict) -> Tensor:
    """:func:`cluster_modes` on validated inputs of the compute dtype (one row chunk), with the
    options of :func:`cluster_options`.

    Works in a points-last layout (B, h, W, P): sorting and scanning along a contiguous
    dimension is faster on CPU than along dim 1 of (B, P, h, W).
    """
    radius, min_pts, drop_noise = options["radius"], options["min_pts"], options["drop_noise"]
    label_weight, label_scale, max_clusters = options["label_weight"], options["label_scale"], options["max_clusters"]
    b_, n, _, h, w = pts.shape
    dt = pts.dtype
    dev = pts.device
    label_ok = valid_disparity(label, num_bins, allow_zero=True)
    p = n + 1  # member points, then the label point

    last = pts.permute(0, 3, 4, 1, 2)  # (B, h, W, N, 3)
    w_all = torch.cat([last[..., 0], torch.full_like(label, label_weight).unsqueeze(-1)], -1)
    mu_all = torch.cat([last[..., 1], torch.where(label_ok, label, 0).unsqueeze(-1)], -1)
    b_all = torch.cat([last[..., 2], torch.full_like(label, label_scale).unsqueeze(-1)], -1)
    valid = torch.cat([last[..., 0] > 0, label_ok.unsqueeze(-1)], -1) & torch.isfinite(mu_all)
    valid &= label_ok.unsqueeze(-1)  # a pixel without a label gets no target at all

    inf = torch.tensor(float("inf"), dtype=dt, device=dev)
    s, perm = torch.sort(torch.where(valid, mu_all, inf), dim=-1, stable=True)
    valid = valid.gather(-1, perm)
    is_label = perm == n
    # Neighbourhood tests in float64: a gap between float32 points is then exact, so one of
    # exactly ``radius`` (integer mu of one-bin modes, 3 bins apart) is never rounded across.
    g = s.to(torch.float64)
    inf64 = inf.to(torch.float64)

    if min_pts <= 2:
        # Every point with a neighbour is a core point, so there are no border points and
        # clusters are the runs of sorted points with gaps <= radius: no neighbourhood counts.
        gap_prev = g - torch.cat([torch.full_like(g[..., :1], -math.inf), g[..., :-1]], -1)
        if min_pts <= 1:
            core = valid
        else:
            gap_next = torch.cat([g[..., 1:], torch.full_like(g[..., :1], math.inf)], -1) - g
            core = valid & ((gap_prev <= radius) | (gap_next <= radius))
        start = core & (gap_prev > radius)
        border = torch.zeros_like(core)
        singleton = valid & ~core & (is_label | (not drop_noise))
    else:
        # Neighbourhood sizes (valid points sort first, invalid ones sit at +inf).
        upper = torch.searchsorted(g, g + radius, right=True)
        lower = torch.searchsorted(g, g - radius, right=False)
        count = upper - lower
        core = valid & (count >= min_pts)

        # Clusters start at a core whose previous core lies more than radius below it.
        prev_core = running_max(torch.where(core, g, -inf64), -1)
        prev_core = torch.cat([torch.full_like(g[..., :1], -math.inf), prev_core[..., :-1]], -1)
        start = core & (g - prev_core > radius)

        next_core = running_min_reversed(torch.where(core, g, inf64), -1)
        near_left = valid & ~core & (g - prev_core <= radius)
        near_right = valid & ~core & (next_core - g <= radius)
        border = near_left | near_right
        singleton = valid & ~core & ~border & (is_label | (not drop_noise))
    opens = start | singleton
    ids = opens.to(torch.int64).cumsum(-1) - 1  # cluster of the last opening at or before i

    if min_pts > 2:
        # A border point between two clusters joins the one whose first core (in point order)
        # comes first, as scikit-learn's expansion order does.
        pos = torch.arange(p, device=dev)
        code = torch.where(core, pos * 2 + start.to(torch.int64), torch.full_like(perm, 2 * p + 1))
        next_code = running_min_reversed(code, -1)
        right_id = ids + torch.remainder(next_code, 2)
        seeds = torch.full((b_, h, w, p + 1), p, dtype=torch.int64, device=dev)
        core_ids = torch.where(core, ids, torch.full_like(ids, p))
        seeds.scatter_reduce_(-1, core_ids, torch.where(core, perm, p), reduce="amin")
        left_seed = seeds.gather(-1, ids.clamp(0, p))
        right_seed = seeds.gather(-1, right_id.clamp(0, p))
        take_right = near_right & (~near_left | (right_seed < left_seed))
        ids = torch.where(border & take_right, right_id, ids)

    member = core | border | singleton
    slot = torch.where(member, ids, torch.full_like(ids, p))  # slot p collects the dropped

    def fuse(values: Tensor) -> Tensor:
        acc = torch.zeros(b_, h, w, p + 1, dtype=dt, device=dev)
        return acc.scatter_add_(-1, slot, torch.where(member, values, 0))[..., :p]

    size = fuse(torch.ones_like(s))
    total_w = fuse(w_all.gather(-1, perm))
    sum_mu = fuse(s.where(valid, 0))
    sum_b = fuse(b_all.gather(-1, perm))
    label_slot = torch.where(is_label & member, slot, torch.full_like(slot, -1)).amax(-1, keepdim=True)
    slots = torch.arange(p, device=dev)
    is_label_cluster = slots == label_slot
    present = size > 0

    # Order: label cluster first, then by total weight; ties to the smaller mu (lower slot).
    rank_value = torch.where(is_label_cluster, inf, total_w).float().clamp_min(0)
    keys = pack_order_key(rank_value, slots.expand_as(rank_value), present, p)
    k_out = max_clusters if max_clusters is not None else int(present.sum(-1).amax()) if present.numel() else 0
    kk = min(k_out, p)
    top = torch.topk(keys, kk, dim=-1, sorted=True).values
    order = unpack_order_index(top, p).clamp(0, p - 1)
    keep = top >= 0

    safe = size.clamp_min(1)
    mean_w = (total_w / safe).gather(-1, order)
    mean_mu = (sum_mu / safe).gather(-1, order)
    mean_b = (sum_b / safe).gather(-1, order)
    mean_mu = torch.where(is_label_cluster.expand_as(size).gather(-1, order), label.unsqueeze(-1), mean_mu)
    out = torch.stack(
        [
            torch.where(keep, mean_w, EMPTY_SLOT[0]),
            torch.where(keep, mean_mu, EMPTY_SLOT[1]),
            torch.where(keep, mean_b, EMPTY_SLOT[2]),
        ],
        dim=-1,
    ).permute(0, 3, 4, 1, 2)  # (B, h, W, K', 3) -> (B, K', 3, h, W)
    return pad_slots(out, k_out)
