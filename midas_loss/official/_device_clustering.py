"""The release's chain clustering on the accelerator's schedule (internal to
:mod:`midas_loss.official`).

The same float operations as :func:`midas_loss.official.clustering._cluster_chunk` (results
equal bit for bit), arranged for a GPU: the seed order is one stable sort (by weight, then
input order) made before the rounds, a round is a dozen operations on (points, pixels) masks,
and the chain sums of all rounds are added at once by :func:`ordered_sum_runs`, which adds in
the order of :func:`midas_loss.official.clustering.ordered_sum` with one operation per position
in a run instead of one per point.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..core.slots import EMPTY_SLOT

__all__ = ["ClusterKnobs", "cluster_device", "label_points", "ordered_sum_runs"]


class ClusterKnobs(NamedTuple):
    """The release clustering's validated settings (internal API), as every back-end takes
    them: see :func:`~midas_loss.official.official_cluster_modes`."""

    radius: float
    min_pts: int
    label_weight: float
    label_scale: float
    label_repeats: int
    rounds: int


def ordered_sum_runs(t: Tensor, power: int, levels: int) -> Tensor:
    """:func:`~midas_loss.official.clustering.ordered_sum` over dim 1, the runs added side by side.

    Every run of ``2 ** power`` terms is summed from zero (all runs at once, one addition per
    position; the last, short run is padded with +0 terms, which leave a sum unchanged), then
    the run sums are folded into ``levels`` partial sums in the CPU code's order.

    Args:
        t: C channels of N terms per pixel.
        power: ``sum_level_power(N)``.
        levels: ``SUM_LEVELS``.

    Shape:
        - t: (C, N, n)
        - output: (C, n)
    """
    chans, num, n = t.shape
    step = 1 << power
    mask = step - 1
    full, rem = divmod(num, step)
    runs = full + (rem > 0)
    if runs * step != num:
        padded = t.new_zeros(chans, runs * step, n)
        padded[:, :num] = t
        t = padded
    acc = t.new_zeros(chans, runs, n)
    for term in t.view(chans, runs, step, n).unbind(2):
        acc.add_(term)
    sums = acc.unbind(1)
    level = t.new_zeros(levels, chans, n)
    lv = level.unbind(0)
    i = 0
    for r in range(full):
        i += step
        lv[1].add_(sums[r])
        for j in range(2, levels):
            if i & (mask << ((j - 1) * power)):
                break
            lv[j].add_(lv[j - 1])
            lv[j - 1].zero_()
    out = sums[full] if rem else lv[0]
    for j in range(1, levels):
        out.add_(lv[j])
    return out


def label_points(
    w: Tensor, mu: Tensor, b: Tensor, label: Tensor, knobs: ClusterKnobs
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The points of both schedules' clustering: the members' then the label point (internal API).

    Returns:
        ``label_ok`` (finite labels), the points' weights, scales, locations (the label's 0
        where not finite), multiplicities (the label's ``label_repeats``) and validity
        (``w > 0``; the label where finite).

    Shape:
        - w, mu, b: (N, n)
        - label: (n,)
        - output: (n,), then (N + 1, n) each
    """
    num, n = w.shape
    dtype, device = w.dtype, w.device
    label_ok = torch.isfinite(label)
    full = torch.full((1, n), 1.0, dtype=dtype, device=device)
    weights = torch.cat([w, full * knobs.label_weight])
    scales = torch.cat([b, full * knobs.label_scale])
    locs = torch.cat([mu, torch.where(label_ok, label, 0.0).unsqueeze(0)])
    mult = torch.cat([torch.ones(num, n, dtype=dtype, device=device), full * float(knobs.label_repeats)])
    valid = torch.cat([w > 0, label_ok.unsqueeze(0)])
    return label_ok, weights, scales, locs, mult, valid


def cluster_device(
    w: Tensor, mu: Tensor, b: Tensor, label: Tensor, knobs: ClusterKnobs, *, power: int, levels: int
) -> Tensor:
    """Official clustering of member points and labels, as the CPU schedule's code does it.

    Args:
        w, mu, b: The member points' channels, in the compute dtype.
        label: The labels (non-finite: empty slots only).
        knobs: The settings of :func:`~midas_loss.official.official_cluster_modes`.
        power, levels: The chain sums' order (:func:`ordered_sum_runs`).

    Returns:
        Fused ``(w, mu, b)`` per round.

    Shape:
        - w, mu, b: (N, n)
        - label: (n,)
        - output: (rounds, 3, n)
    """
    radius, min_pts, rounds = knobs.radius, knobs.min_pts, knobs.rounds
    n = w.shape[1]
    dtype, device = w.dtype, w.device
    label_ok, weights, scales, locs, mult, valid = label_points(w, mu, b, label, knobs)
    npts = weights.shape[0]
    s, order = torch.sort(torch.where(valid, locs, torch.inf), dim=0, stable=True)
    ws, bs, ms = torch.stack([weights, scales, mult]).gather(1, order.expand(3, npts, n)).unbind(0)
    vs = valid.gather(0, order)
    locs_s = torch.where(vs, s, 0.0)
    # seed priority: largest weight, then first in input order (the CPU code's tie rule)
    by_weight = torch.sort(weights, dim=0, descending=True, stable=True)[1]
    pos = torch.arange(npts, device=device).unsqueeze(1)
    rank = torch.empty_like(by_weight).scatter_(0, by_weight, pos.expand(npts, n)).gather(0, order)
    # chain ends: the first point at or right of the seed without a link to its right
    # neighbour (a suffix minimum), the last point at or left of it without a link to its
    # left neighbour (a prefix maximum); integers, so the scans are exact
    end_r = pos.expand(npts, n).clone()
    end_l = end_r.clone()
    if npts > 1:
        both = vs[:-1] & vs[1:]
        end_r[:-1].masked_fill_(both & (s[1:] <= s[:-1] + radius), npts - 1)
        end_l[1:].masked_fill_(both & (s[:-1] >= s[1:] - radius), 0)
    end_r = end_r.flip(0).cummin(0)[0].flip(0)
    end_l = end_l.cummax(0)[0]
    free = torch.where(vs, rank, npts)  # the rank of a point still alive, npts once removed
    chains = torch.empty(rounds, npts, n, dtype=torch.bool, device=device)
    alive = torch.empty(rounds, npts, n, dtype=torch.bool, device=device)
    bests = []
    for chain, alive_k in zip(chains.unbind(0), alive.unbind(0), strict=True):
        best, seed = free.min(0, keepdim=True)
        torch.logical_and(pos >= end_l.gather(0, seed), pos <= end_r.gather(0, seed), out=chain)
        torch.lt(free, npts, out=alive_k)
        free.masked_fill_(chain, npts)
        bests.append(best)
    has = torch.cat(bests) < npts
    chains &= has.unsqueeze(1)
    cm = ms * chains
    count = cm.sum(1)
    safe = torch.where(count > 0, count, 1.0).unsqueeze(1)
    ok = (has & (count >= min_pts)).unsqueeze(1)
    terms = torch.stack([ws, locs_s, bs]) * cm.unsqueeze(1)
    terms[:, 0] *= alive
    sums = ordered_sum_runs(terms.view(rounds * 3, npts, n), power, levels)
    sums = sums.view(rounds, 3, n) / safe
    # the empty slot (0, 0, 1), filled on the device (a copy from the host would synchronise)
    empty = torch.zeros(1, 3, 1, dtype=dtype, device=device)
    empty[:, 2] = EMPTY_SLOT[2]
    return torch.where(ok & label_ok, sums, empty)
