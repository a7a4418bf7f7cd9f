"""The release's chain clustering (``preset="official"``): :func:`official_cluster_modes`.

This reproduces what the authors' released code (xxxupeng/MIDAS at 98b5a0f, ``generation.py``:
``mode_clustering`` and the generation loop around it) computes, vectorized over all pixels;
the paper preset's DBSCAN lives in :mod:`midas_loss.clustering`. Pixels are processed in row
chunks of at most :data:`CHUNK_ELEMENTS` work-space elements.

The chain sums (of w, mu and b) are accumulated over the sorted points in one fixed order,
:func:`ordered_sum`: runs of ``2 ** sum_level_power(N)`` points (16 below 2 ** 20 points) summed
from zero, folded into up to three coarser partial sums. That is the grouping torch's CPU
``sum`` over a reduced dimension uses on its vectorized path; written out, it no longer depends
on where a pixel lies in its chunk, on the thread count or on the SIMD width (torch sums the
columns left over by its vector blocks in another order), so a pixel's target does not depend
on the image around it, and the compiled kernel (:mod:`midas_loss.kernels.official_numba`)
can use the same order.

On the accelerator's schedule (:mod:`midas_loss.core.schedule`) the same float operations run
in an arrangement with far fewer operations, in chunks of
:data:`midas_loss.kernels.chunks.OFFICIAL_DEVICE_ELEMENTS`: :mod:`._device_clustering`, with
the same results bit for bit.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.checks import (
    check_disparity,
    check_finite,
    check_number,
    check_params,
    check_same_device,
)
from ..core.dtypes import compute_dtype
from ..core.schedule import device_schedule
from ..core.slots import EMPTY_SLOT
from ..kernels import chunks
from ..kernels.chunks import row_ranges, rows_per_chunk
from ._device_clustering import ClusterKnobs, cluster_device, label_points
from .modes import CHUNK_ELEMENTS, RELEASE_ROUNDS

__all__ = [
    "CHUNK_ELEMENTS",
    "RELEASE_LABEL_REPEATS",
    "SUM_LEVELS",
    "ClusterKnobs",
    "check_slots_and_label",
    "cluster_knobs",
    "official_cluster_modes",
    "ordered_sum",
    "sum_level_power",
]

#: How many times the release's generation loop appends the label point.
RELEASE_LABEL_REPEATS: int = 3

#: Partial-sum levels of :func:`ordered_sum` (those of torch's CPU ``multi_row_sum``).
SUM_LEVELS: int = 4


def cluster_knobs(
    radius: float,
    min_pts: int,
    label_weight: float,
    label_scale: float,
    label_repeats: int,
    rounds: int,
    rounds_name: str = "rounds",
) -> ClusterKnobs:
    """Check the clustering's settings (``rounds_name``: the argument ``rounds`` came as) and
    return them as :class:`ClusterKnobs` (internal API)."""
    return ClusterKnobs(
        radius=float(check_number("radius", radius, minimum=0.0)),
        min_pts=int(check_number("min_pts", min_pts, minimum=1, integer=True)),
        label_weight=float(check_number("label_weight", label_weight, minimum=0.0, strict_min=True)),
        label_scale=float(check_number("label_scale", label_scale, minimum=0.0, strict_min=True)),
        label_repeats=int(check_number("label_repeats", label_repeats, minimum=1, integer=True)),
        rounds=int(check_number(rounds_name, rounds, minimum=1, integer=True)),
    )


def sum_level_power(num: int) -> int:
    """log2 of the run length of :func:`ordered_sum` over ``num`` points (internal API):
    ``max(4, ceil(log2(num)) // SUM_LEVELS)``, with ``ceil(log2(num)) = 1`` for ``num <= 2``."""
    ceil_log2 = 1 if num <= 2 else int(num - 1).bit_length()
    return max(4, ceil_log2 // SUM_LEVELS)


def ordered_sum(t: Tensor) -> Tensor:
    """Sum over dim 1 in the fixed order described in the module docstring (internal API).

    Args:
        t: C channels of N terms per pixel.

    Returns:
        The C sums per pixel.

    Shape:
        - t: (C, N, n)
        - output: (C, n)
    """
    num = t.shape[1]
    power = sum_level_power(num)
    step = 1 << power
    mask = step - 1
    acc = t.new_zeros((SUM_LEVELS, t.shape[0], t.shape[2]))
    i = 0
    while i + step <= num:
        for _ in range(step):
            acc[0].add_(t[:, i])
            i += 1
        for j in range(1, SUM_LEVELS):
            acc[j].add_(acc[j - 1])
            acc[j - 1].zero_()
            if i & (mask << (j * power)):
                break
    while i < num:
        acc[0].add_(t[:, i])
        i += 1
    for j in range(1, SUM_LEVELS):
        acc[0].add_(acc[j])
    return acc[0]


def _cluster_chunk(w: Tensor, mu: Tensor, b: Tensor, label: Tensor, knobs: ClusterKnobs) -> Tensor:
    """Official clustering of member points (N, n) and labels (n,); returns (rounds, 3, n)."""
    radius, min_pts, rounds = knobs.radius, knobs.min_pts, knobs.rounds
    n = w.shape[1]
    dtype, device = w.dtype, w.device
    label_ok, weights, scales, locs, mult, valid = label_points(w, mu, b, label, knobs)
    npts = weights.shape[0]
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
    vals = torch.stack([ws, locs_s, bs])  # (3, npts, n): the summed channels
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
        terms = vals * cm
        terms[0] *= alive
        sums = ordered_sum(terms) / safe
        out[k, 0] = torch.where(ok, sums[0], 0.0)
        out[k, 1] = torch.where(ok, sums[1], 0.0)
        out[k, 2] = torch.where(ok, sums[2], EMPTY_SLOT[2])
        alive = alive & ~chain
    empty = torch.tensor(EMPTY_SLOT, dtype=dtype, device=device).view(1, 3, 1)
    return torch.where(label_ok.view(1, 1, n), out, empty)


def check_slots_and_label(name: str, params: Tensor, disp: Tensor) -> tuple[Tensor, Tensor]:
    """Check mode slots ``name`` (B, K, 3, H, W) and their label ``disp`` (B, H, W) (internal
    API); returns both."""
    params = check_params(name, params)
    batch, _, _, height, width = params.shape
    return params, check_disparity("disp", disp, batch, height, width)


def official_cluster_modes(
    modes: Tensor,
    disp: Tensor,
    *,
    radius: float = 3.0,
    min_pts: int = 2,
    label_weight: float = 1.0,
    label_scale: float = 0.8,
    label_repeats: int = RELEASE_LABEL_REPEATS,
    rounds: int = RELEASE_ROUNDS,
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
      :func:`midas_loss.official.correction.official_label_correction`).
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
    modes, disp = check_slots_and_label("modes", modes, disp)
    batch, num, _, height, width = modes.shape
    check_same_device(("modes", "disp"), (modes, disp))
    if check_values:
        check_finite("modes", modes)
    knobs = cluster_knobs(radius, min_pts, label_weight, label_scale, label_repeats, rounds)
    rounds = knobs.rounds
    cdtype = compute_dtype(modes.dtype)
    out = torch.empty(batch, rounds, 3, height, width, dtype=modes.dtype, device=modes.device)
    if out.numel() == 0:
        return out
    if device_schedule(modes.device):
        return _cluster_modes_device(modes, disp, out, cdtype, knobs)
    rows = rows_per_chunk(8 * (num + 1) * width, CHUNK_ELEMENTS, height)
    for bi in range(batch):
        for h0, h1 in row_ranges(height, rows):
            part = modes[bi, :, :, h0:h1].to(cdtype)
            w, mu, b = (part[:, c].reshape(num, (h1 - h0) * width) for c in range(3))
            label = disp[bi, h0:h1].reshape(-1).to(cdtype)
            res = _cluster_chunk(w, mu, b, label, knobs)
            out[bi, :, :, h0:h1] = res.view(rounds, 3, h1 - h0, width).to(modes.dtype)
    return out


def device_cluster_work(points: int, rounds: int) -> int:
    """Work-space elements per pixel of the clustering on the accelerator's schedule
    (internal API): about ``4 * rounds + 8`` per point."""
    return points * (4 * rounds + 8)


def _cluster_modes_device(
    modes: Tensor, disp: Tensor, out: Tensor, dtype: torch.dtype, knobs: ClusterKnobs
) -> Tensor:
    """:func:`official_cluster_modes` on the accelerator's schedule: chunks of the device
    budget (:data:`midas_loss.kernels.chunks.OFFICIAL_DEVICE_ELEMENTS`), the same results."""
    batch, num, _, height, width = modes.shape
    rounds = knobs.rounds
    budget = chunks.budget_for(modes.device, CHUNK_ELEMENTS, chunks.OFFICIAL_DEVICE_ELEMENTS)
    per_row = device_cluster_work(num + 1, rounds) * width
    power = sum_level_power(num + 1)
    for bs, rs in chunks.chunk_slices(batch, height, per_row, budget):
        part = modes[bs, :, :, rs]
        nb, _, _, nr, _ = part.shape
        w, mu, b = part.permute(2, 1, 0, 3, 4).reshape(3, num, nb * nr * width).to(dtype).unbind(0)
        label = disp[bs, rs].reshape(-1).to(dtype)
        res = cluster_device(w, mu, b, label, knobs, power=power, levels=SUM_LEVELS)
        out[bs, :, :, rs] = res.view(rounds, 3, nb, nr, width).permute(2, 0, 1, 3, 4)
    return out
