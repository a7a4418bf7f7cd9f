"""Writing a pixel's ranked clusters into output slots, for the compiled kernels (internal API).

:func:`widen_slots` is the one rule for a first pass that wrote a fixed number of slots and
every pixel's cluster count: the output then has as many slots as the largest count.

Shared by the clustering kernel (:mod:`.cluster_numba`), the fused paper-preset kernel
(:mod:`.target_numba`) and the official-preset kernel (:mod:`.official_numba`): a slot is
(w, mu, b) of one cluster, the means of its points with mu the label for the label's cluster,
and the slots after a pixel's clusters are empty, :data:`~midas_loss.core.slots.EMPTY_SLOT`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..core.slots import EMPTY_SLOT, fill_empty
from .runtime import njit

__all__ = ["EMPTY_B", "EMPTY_MU", "EMPTY_W", "widen_slots"]

#: (w, mu, b) of an empty slot, as module-level constants the compiled kernels can read.
EMPTY_W, EMPTY_MU, EMPTY_B = EMPTY_SLOT


@njit(inline="always")
def _slot(c, label_c, lab, cnt, tw, tmu, tb):  # pragma: no cover - compiled
    """(w, mu, b) of cluster ``c``: the means of its points, mu the label for the label's cluster.

    The arrays are read here and only scalars reach :func:`_means`: an array passed on to an
    inlined helper inside a loop costs a reference count increment and decrement (atomic) per
    array and iteration, which was a tenth of the fused target's time.
    """
    return _means(cnt[c], tw[c], tmu[c], tb[c], c == label_c, lab)


@njit(inline="always")
def _means(n, w_sum, mu_sum, b_sum, is_label, lab):  # pragma: no cover - compiled
    """A cluster's (w, mu, b) from its size and sums; mu is the label for the label's cluster."""
    return w_sum / n, lab if is_label else mu_sum / n, b_sum / n


@njit(inline="always")
def _write_slots(res, x, k_out, nc, label_c, lab, order, cnt, tw, tmu, tb):  # pragma: no cover
    """Pixel ``x``'s ranked cluster means into ``res[:, :, x]``, then empty slots (0, 0, 1)."""
    for j in range(k_out):
        if j < nc:
            c = order[j]
            res[j, 0, x], res[j, 1, x], res[j, 2, x] = _means(cnt[c], tw[c], tmu[c], tb[c], c == label_c, lab)
        else:
            res[j, 0, x] = EMPTY_W
            res[j, 1, x] = EMPTY_MU
            res[j, 2, x] = EMPTY_B


@njit(inline="always")
def _store_pixel(
    out, res, counts, b, y, x, k_out, nc, label_c, lab, order, cnt, tw, tmu, tb, redo_above
):  # pragma: no cover - compiled
    """Pixel ``x``'s slots into the row buffer ``res`` (first pass, with its count) or ``out``."""
    if redo_above < 0:
        counts[b, y, x] = nc
    _write_slots(res, x, k_out, nc, label_c, lab, order, cnt, tw, tmu, tb)
    if redo_above >= 0:
        for j in range(k_out):
            for ch in range(3):
                out[b, j, ch, y, x] = res[j, ch, x]


@njit(inline="always")
def _store_row(out, res, b, y, k_out, redo_above):  # pragma: no cover - compiled
    """Row ``y``'s buffer into ``out`` on the first pass, element by element (see :func:`njit`)."""
    if redo_above < 0:
        for j in range(k_out):
            for ch in range(3):
                for x in range(res.shape[2]):
                    out[b, j, ch, y, x] = res[j, ch, x]


def widen_slots(out: Tensor, counts: np.ndarray, fixed: bool = False) -> tuple[Tensor, bool]:
    """The output of a first pass that wrote ``S = out.shape[1]`` slots and each pixel's cluster
    count ``counts``, with ``K'`` = the largest count slots; and whether some pixels have more
    than ``S`` clusters (their slots past ``S`` are empty in the result, still to be written).
    ``fixed``: ``S`` was asked for (``max_clusters``), so ``out`` is the result as it is.

    Shape:
        - out: (B, S, 3, H, W)
        - counts: (B, H, W)
        - output: (B, K', 3, H, W)
    """
    if fixed:
        return out, False
    slots = out.shape[1]
    k_out = int(counts.max()) if counts.size else 0
    if k_out <= slots:
        return (out if k_out == slots else out[:, :k_out].clone()), False
    b, _, c, h, w = out.shape
    full = torch.empty(b, k_out, c, h, w, dtype=out.dtype)
    full[:, :slots] = out
    fill_empty(full[:, slots:], dim=2)
    return full, True
