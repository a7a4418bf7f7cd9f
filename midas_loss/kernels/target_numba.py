"""Fused compiled CPU kernel of the paper preset's target (internal API; needs numba).

:func:`midas_loss.midas_target` with ``preset="paper"`` is Algorithm 1 on every member
(:func:`midas_loss.find_modes`) followed by DBSCAN along mu with the label point and cluster
means (:func:`midas_loss.cluster_modes`). Run one after the other, the second step needs every
member's modes for the whole image at once (about 60 slots per member on noisy volumes). This
kernel does both per block of :data:`~midas_loss.kernels.modes_numba.BLOCK` pixels of a row, with
per-thread scratch only:

1. for each member in turn, Algorithm 1 on the block's pixels
   (:func:`~midas_loss.kernels.modes_numba._block_modes`, the code of the modes kernel: the same
   edge and peak tests in the volume's dtype, the same extraction order, the same float64 sums,
   the results rounded to the volume's dtype), keeping the first ``max_modes`` modes of each
   pixel in extraction order (all of them when ``max_modes`` is None);
2. per pixel, the modes with ``w > 0`` and a finite mu, member after member in extraction order,
   then the label point, are clustered and ranked by
   :func:`~midas_loss.kernels.cluster_numba._label_and_cluster` and written by
   :func:`~midas_loss.kernels.slots_numba._store_pixel` (the code of the clustering kernel:
   the same sort, DBSCAN rules, sums, ranking and label cluster centred on the label).

The points reach the clustering with the same values as when the two kernels run one after
the other (the empty slots that pad each member's modes to a common K have ``w = 0`` and never
join), member after member, so the result is the same bit for bit. With ``min_pts <= 2`` a
pixel that keeps all of a member's modes takes them in bin order, not extraction order, and
skips their ranking: the clustering sees the points sorted by (mu, point index), and a
member's modes then have strictly increasing mu in both orders (:func:`_block_modes` checks
it), so the sorted sequence, the chains and their sums are the same. (DBSCAN's border rule for
``min_pts > 2`` depends on the point order: those pixels are ranked.)

When ``max_clusters`` is None the number of output slots K' is the largest cluster count over
all pixels, known only at the end: as in the clustering kernel, a first pass writes at most
:data:`~midas_loss.kernels.cluster_numba.FIRST_SLOTS` slots and every pixel's count. The slots
past those go to a spill list per row (:data:`SPILL_PER_PIXEL` entries per pixel of the row),
scattered into the output afterwards; only the pixels of rows whose list would overflow are
recomputed, in a second pass (gathered into blocks), which finds their modes again.
Rows of pixels (B * H) run in parallel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from .cluster_numba import (
    FIRST_SLOTS,
    _cluster_scratch,
    _gather_points,
    _label_and_cluster,
    _label_ok,
    option_scalars,
)
from .modes_numba import (
    _DE_BRUIJN_TABLE,
    BLOCK,
    _block_modes,
    _load_row,
    _modes_scratch,
)
from .runtime import as_array, njit, run, scalar, typed_list
from .slots_numba import _slot, _store_pixel, _store_row, widen_slots
from .values import _block_ok, _raise_invalid, _rows_valid

__all__ = ["target_numba"]

#: Capacity of a row's spill list, in entries per pixel of the row: slots past the first pass's
#: that the first pass keeps, so that only rows with more need the second pass (which finds
#: the modes of all members again).
SPILL_PER_PIXEL = 2


@njit()
def _target_kernel(
    first, step, xs, label, num_bins, eps, sigma, k, radius, min_pts, label_weight, label_scale, drop_noise, redo_above, out,
    counts, spill, spill_x, spill_v, spill_n, block, table, check, valid,
):  # pragma: no cover - compiled (numba does not report coverage)
    """Target of every pixel from the members ``xs`` (a typed list of M (B, D, H, W) volumes) and
    the labels ``label`` (B, H, W), ``k`` modes at most per member and pixel.

    Writes the first ``out.shape[1]`` ranked clusters into ``out``, empty slots (0, 0, 1) after
    them. ``redo_above < 0``: every pixel, and its cluster count goes to ``counts``; otherwise
    only the pixels whose ``counts`` exceed ``redo_above`` (``counts`` is read).

    ``spill`` (first pass only): the slots of a pixel past ``out.shape[1]`` go to its row's
    spill list instead, ``spill_n[row]`` entries of ``spill_x`` (column, slot) and ``spill_v``
    (w, mu, b); a row whose list would outgrow its capacity gets ``spill_n[row] = -1`` (its
    pixels need the second pass).

    ``check`` (first pass only): every row of every member is read, and ``valid[row]`` says
    whether all its values pass the rule of :mod:`.values` (Algorithm 1's blocks test it; a
    block without labels, which needs no modes, is tested alone).
    """
    n_members = len(xs)
    nb, nd, nh, nw = xs[0].shape
    k_out = out.shape[1]
    p = n_members * k + 1  # points of a pixel at most: every kept mode, then the label point
    dt = out.dtype
    # Scratch, allocated once per thread (see :func:`~.runtime.run`). Algorithm 1's:
    scratch = _modes_scratch(nd, block, xs[0])
    modes = np.empty((n_members, k, 3, block), dt)  # the block's kept modes, per member
    kept = np.empty((n_members, block), np.int64)
    # The clustering's scratch.
    cl = _cluster_scratch(p, out)
    order, cnt, tw, tmu, tb = cl[3:8]  # what this kernel uses itself
    res = np.empty((k_out, 3, nw), dt)  # the row's output
    any_order = min_pts <= 2  # the chains depend on the points' mu order only (see above)
    cols = np.empty(block, np.int64)  # the second pass's columns
    low = np.empty(block, dt)  # the value rule's scratch, for blocks without labels
    total = np.empty(block, dt)
    lines = np.empty((n_members, nd, 1, nw), dt)  # the row of every member, once needed
    for row in range(first, nb * nh, step):
        b = row // nh
        y = row - b * nh
        loaded = False
        ok = True  # the row's values pass (with ``check``)
        n_spill = 0  # entries in the row's spill list; -1: it overflowed
        pos = 0  # the next column of the row
        while pos < nw:
            # The next block of pixels: contiguous columns in the first pass, the next busy
            # ones in the second.
            if redo_above < 0:
                w0 = pos
                nj = min(block, nw - pos)
                pos += nj
                cols[0] = -1
            else:
                w0 = 0
                nj = 0
                while pos < nw and nj < block:
                    if counts[b, y, pos] > redo_above:
                        cols[nj] = pos
                        nj += 1
                    pos += 1
                if nj == 0:
                    break
            any_label = False
            for j in range(nj):
                lab = label[b, y, w0 + j if cols[0] < 0 else cols[j]]
                any_label |= _label_ok(lab, num_bins)
            if (any_label or check) and not loaded:
                for m in range(n_members):
                    _load_row(xs[m], b, y, lines, m)
                loaded = True
            if any_label:  # no label in the block: no target, no modes needed
                for m in range(n_members):
                    ok &= _block_modes(
                        lines, m, 0, w0, cols, nj, eps, sigma, k, any_order, scratch, modes[m], kept[m], table
                    )
            elif check:  # only the values
                for m in range(n_members):
                    ok &= _block_ok(lines, m, w0, nj, low, total)
            for j in range(nj):
                x = w0 + j if cols[0] < 0 else cols[j]
                lab = label[b, y, x]
                nc = 0
                label_c = 0
                if _label_ok(lab, num_bins):
                    n = 0
                    for m in range(n_members):
                        n = _gather_points(modes[m], kept[m, j], j, n, cl)
                    nc, label_c = _label_and_cluster(
                        n, lab, label_weight, label_scale, num_bins, radius, min_pts, drop_noise, cl
                    )
                _store_pixel(out, res, counts, b, y, x, k_out, nc, label_c, lab, order, cnt, tw, tmu, tb, redo_above)
                if spill and nc > k_out and n_spill >= 0:
                    if n_spill + nc - k_out > spill_x.shape[1]:
                        n_spill = -1
                    else:
                        for jj in range(k_out, nc):
                            spill_x[row, n_spill, 0] = x
                            spill_x[row, n_spill, 1] = jj
                            spill_v[row, n_spill, 0], spill_v[row, n_spill, 1], spill_v[row, n_spill, 2] = _slot(
                                order[jj], label_c, lab, cnt, tw, tmu, tb
                            )
                            n_spill += 1
        _store_row(out, res, b, y, k_out, redo_above)
        if spill:
            spill_n[row] = n_spill
        if check:
            valid[row] = ok


def target_numba(
    members: Sequence[Tensor],
    disp: Tensor,
    options: dict,
    *,
    eps: float,
    sigma: float,
    max_modes: int | None,
    check: str | None = None,
) -> Tensor:
    """:func:`midas_loss.midas_target` (paper preset) with the fused kernel on validated inputs.

    ``members`` must be float32 or float64 CPU volumes of one dtype, the compute dtype; they
    are read in place when contiguous (else copied). ``disp`` is converted to that dtype.
    ``options``: the clustering's, from :func:`midas_loss.clustering.cluster_options`. The kernel is compiled once per dtype, whatever the
    number of members. ``check``: the members' argument name, under which their values are
    checked as the kernel reads them (None: not checked).

    Shape:
        - members: M x (B, D, H, W)
        - disp: (B, H, W)
        - output: (B, K', 3, H, W), K' = ``max_clusters`` or the largest cluster count.
    """
    dt = members[0].dtype
    b_, d, h, w = members[0].shape
    xs = typed_list([as_array(m.contiguous()) for m in members])
    label = as_array(disp.to(dt).contiguous())
    # Per member and pixel at most D modes (every bin a peak, on a plateau).
    k = max_modes if max_modes is not None else d
    max_clusters = options["max_clusters"]
    slots = max_clusters if max_clusters is not None else FIRST_SLOTS
    counts = np.zeros((b_, h, w), dtype=np.int64)
    out = torch.empty(b_, slots, 3, h, w, dtype=dt)
    args = (scalar(d, dt), scalar(eps, dt), scalar(sigma, dt), int(k), *option_scalars(options, dt))
    spill = max_clusters is None
    cap = SPILL_PER_PIXEL * w if spill else 0
    spill_x = np.empty((b_ * h, cap, 2), dtype=np.int32)
    spill_v = np.empty((b_ * h, cap, 3), dtype=out.numpy().dtype)
    spill_n = np.zeros(b_ * h, dtype=np.int64)
    valid = _rows_valid(b_ * h, check)
    if counts.size:
        run(_target_kernel, b_ * h, xs, label, *args, -1, as_array(out), counts, spill, spill_x, spill_v, spill_n, BLOCK,
            _DE_BRUIJN_TABLE, check is not None, valid)
    _raise_invalid(check, valid, members)
    full, more = widen_slots(out, counts, fixed=max_clusters is not None)
    if not more:
        return full
    del out
    # Some pixels have more clusters than the first pass kept: their further slots from the
    # spill lists, and a second pass for the rows whose list overflowed.
    n = torch.from_numpy(spill_n)
    listed = torch.arange(cap).view(1, cap) < n.view(-1, 1)  # (B * H, cap)
    rows = torch.arange(b_ * h).view(-1, 1).expand(-1, cap)[listed]
    where = torch.from_numpy(spill_x)[listed].long()
    full[rows // h, where[:, 1], :, rows % h, where[:, 0]] = torch.from_numpy(spill_v)[listed]
    overflowed = n < 0
    if bool(overflowed.any()):
        counts.reshape(b_ * h, w)[~overflowed.numpy()] = 0  # only the overflowed rows again
        run(_target_kernel, b_ * h, xs, label, *args, slots, as_array(full), counts, False, spill_x, spill_v, spill_n,
            BLOCK, _DE_BRUIJN_TABLE, False, valid)
    return full
