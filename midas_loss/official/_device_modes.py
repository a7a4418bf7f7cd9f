"""The release's mode split on the accelerator's schedule (internal to :mod:`midas_loss.official`).

The same float operations as :func:`midas_loss.official.modes._split_chunk` (so the results
are equal bit for bit), arranged for a GPU, where every ATen operation is a kernel launch:

* The per-cell suffix sums of ``p`` and ``d * p`` are the one sequential part: one fused
  ``addcmul`` per bin (the sums must be added in the CPU code's order to stay bit for bit).
* The per-cell maxima (the round keys) come from ``scatter_reduce(amax)`` over cell ids
  (a maximum does not depend on the order), instead of a per-bin scan.
* The rounds only pick cells and update the keys (a few operations on per-pixel vectors per
  round); the modes' ``(w, mu, b)`` of all rounds are computed afterwards in one vectorized
  pass (they depend on the picked cells only).

A chunk holds the pixels of all members side by side, so the number of operations does not
depend on the member count or the image size beyond the chunk count.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from ..core.slots import EMPTY_SLOT

__all__ = ["span_modes", "split_device", "split_tables"]


def split_tables(num_bins: int, n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """The work table of :func:`split_device`: fill ``table[2]`` with the volume ``p``.

    Shape:
        - output: (3, D, n)
    """
    return torch.empty(3, num_bins, n, dtype=dtype, device=device)


def split_device(table: Tensor, eps: float, rounds: int) -> Tensor:
    """Official mode split of the pixels in ``table[2]`` (overwrites ``table[:2]``).

    Args:
        table: From :func:`split_tables`, ``table[2]`` holding ``p`` (bins x pixels) in the
            compute dtype.
        eps: Threshold of the edge rule and of the empty-mode rule.
        rounds: Extraction rounds (slots).

    Returns:
        Mode parameters ``(w, mu, b)`` per round, exactly those of the CPU schedule's code.

    Shape:
        - table: (3, D, n)
        - output: (rounds, 3, n)
    """
    _, num_bins, n = table.shape
    dtype, device = table.dtype, table.device
    last = num_bins - 1
    x = table[2]
    # edge map, as in modes._split_chunk (cont[d]: bin d continues the cell of bin d-1)
    cont_b = torch.ones(num_bins, n, dtype=torch.bool, device=device)
    if num_bins >= 3:
        dif = x[1:] - x[:-1]
        cur, nxt = dif[:-1], dif[1:]
        edge = ((cur < eps) & (nxt > eps)).logical_or_((cur < -eps) & (nxt > -eps))
        torch.logical_not(edge, out=cont_b[1:-1])
        del dif, cur, nxt, edge
    cont_b[0] = False
    bins = torch.arange(num_bins, dtype=dtype, device=device).unsqueeze(1)

    # suffix sums of (p, d * p) to the end of each bin's cell, in the CPU code's order
    cont = cont_b.to(dtype)
    table[0] = x
    torch.mul(x, bins, out=table[1])
    sums, cs = table[:2].unbind(1), cont.unbind(0)
    for d in range(last - 1, -1, -1):
        sums[d].addcmul_(sums[d + 1], cs[d + 1])

    # per-cell tables (cell-major, row c = cell c, 1-based; rows past a pixel's last cell are
    # "no cell"): key = the cell's maximum (-1: no cell or removed), tail = the maximum of its
    # bins after the first (0 if none), first = its first bin (D: no cell)
    rows = num_bins + 2
    pix = torch.arange(n, device=device)
    idx = torch.cumsum(cont_b.logical_not_(), 0).mul_(n).add_(pix).view(-1)
    del cont_b
    # kt[0]: key, kt[1]: tail
    kt = torch.empty(2, rows * n, dtype=dtype, device=device)
    key = kt[0].fill_(-1.0)
    key.scatter_reduce_(0, idx, x.reshape(-1), "amax")
    kt[1].zero_().scatter_reduce_(0, idx, torch.mul(x, cont).view(-1), "amax")
    del cont
    first = torch.full((rows * n,), float(num_bins), dtype=dtype, device=device)
    first.scatter_reduce_(0, idx, bins.expand(num_bins, n).reshape(-1), "amin")
    del idx
    cells = key.view(rows, n)[1:]  # row 0 is no cell: picks always land on a pixel's cell
    pix1, pix2 = pix + n, pix + 2 * n

    vals, picked = [], []
    for _ in range(rounds):
        # leftmost cell holding the largest remaining value (the release's argmax). Once that
        # value is <= 0 (an inactive round, an empty slot), every later round is inactive too,
        # so the updates below need no test: removing the cell (key -1) changes nothing seen.
        val, cell = cells.max(0)
        at = torch.add(pix1, cell, alpha=n)
        key.index_fill_(0, at, -1.0)
        # the right neighbour (if any) loses its first bin: its key drops to the maximum of
        # its other bins (no neighbour: key -1, tail 0, unchanged; inactive: key <= 0 <= tail)
        at_next = torch.add(pix2, cell, alpha=n)
        key.index_copy_(0, at_next, kt.index_select(1, at_next).amin(0))
        vals.append(val)
        picked.append(at)
    del kt, key, cells
    active = torch.stack(vals) > 0
    return _modes(table, first, torch.stack(picked), active, eps, last)


def _modes(
    table: Tensor, first: Tensor, at: Tensor, active: Tensor, eps: float, last: int
) -> Tensor:
    """``(w, mu, b)`` of every round's cell (flat cell-table index ``at``, (R, n)) at once.

    The float operations of modes._split_chunk's round body, on (R, n) vectors.
    """
    rounds, n = at.shape
    tab = table.view(3, -1)
    pix = torch.arange(n, device=at.device)
    lo = first.index_select(0, at.view(-1)).view(rounds, n).long()
    own_end = first.index_select(0, (at + n).view(-1)).view(rounds, n).long() - 1
    ext = own_end < last
    hi = own_end + ext
    ps_lo, qs_lo, p_lo = tab.index_select(1, (lo * n + pix).view(-1)).view(3, rounds, n).unbind(0)
    p_hi = tab[2].index_select(0, (hi * n + pix).view(-1)).view(rounds, n)
    # shared bins: lo already removed as an earlier span's right end; hi joins unless it was
    # an earlier span's left end
    earlier = torch.ones(rounds, rounds, dtype=torch.bool, device=at.device).tril_(-1).unsqueeze(2)
    prev_l = torch.where(active, lo, -1).unsqueeze(0)
    prev_r = torch.where(active, hi, -1).unsqueeze(0)
    p_lo = p_lo * ((prev_r == lo.unsqueeze(1)) & earlier).any(1)
    p_hi = p_hi * (ext & ~((prev_l == hi.unsqueeze(1)) & earlier).any(1))

    def upper(idx: Tensor) -> tuple[Tensor, Tensor]:
        return tab[:2].index_select(1, (idx * n + pix).view(-1)).view(2, rounds, n).unbind(0)

    return torch.stack(span_modes(lo, hi, own_end, ps_lo, qs_lo, p_lo, p_hi, active, eps, upper), 1)


def span_modes(
    lo: Tensor,
    hi: Tensor,
    own_end: Tensor,
    ps_lo: Tensor,
    qs_lo: Tensor,
    p_lo: Tensor,
    p_hi: Tensor,
    active: Tensor,
    eps: float,
    upper: Callable[[Tensor], tuple[Tensor, Tensor]],
) -> tuple[Tensor, Tensor, Tensor]:
    """``(w, mu, b)`` of the spans ``[lo, hi]`` (both schedules' round body; internal API).

    Args:
        lo, hi, own_end: A span's first and last bin, and the last bin of its own cell.
        ps_lo, qs_lo: The cell's suffix sums of ``p`` and ``d * p`` from ``lo``.
        p_lo, p_hi: ``p`` at ``lo`` taken off the span (0 unless already removed), ``p`` at
            ``hi`` added to it (0 unless it joins the span).
        active: Rounds that extract a mode (else the empty slot).
        eps: The empty-mode threshold on the span's mass.
        upper: The suffix sums of ``p`` and ``d * p`` at the given bins (of the own cell).
    """
    dtype = ps_lo.dtype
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
    ps_at, mom_at = upper(up_at)
    ps_up = ps_at * up_own + hi_up
    mom_up = mom_at * up_own + hi_f * hi_up
    b = ((mu * (mass - 2.0 * ps_up) - (moment - 2.0 * mom_up)) / safe).clamp_min(0.0)
    keep = active & (mass >= eps)
    return mass * keep, mu * keep, torch.where(keep, b, EMPTY_SLOT[2])
