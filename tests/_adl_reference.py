"""Per-pixel reference of ADL's adaptive multi-modal target, written from the rules of the ADL
release (xxxupeng/ADL, ``losses/gt_distribution.py``) as :mod:`midas_loss.adl` states them: one
pixel at a time, plain Python loops, each cluster grown until it stops changing.
"""

from __future__ import annotations

import math

import numpy as np


def _reflect(j: int, width: int) -> int:
    if j < 0:
        return -j
    if j >= width:
        return 2 * (width - 1) - j
    return j


def ref_adl_pixel(
    row: np.ndarray, x: int, num_bins: int, *, window: int = 9, radius: float = 3.0,
    center_weight: float = 0.8, top_k: int | None = None,
) -> tuple[list[float], list[float], bool]:
    """Weights and locations of the ``window`` clusters of pixel ``x`` of a row of labels that
    are already zeroed where invalid; also whether a tie decided ``top_k``'s cut.

    Arithmetic in the row's dtype (numpy scalars), as the vectorised code computes it.
    """
    dt = row.dtype.type
    width = row.shape[0]
    pad = window // 2
    vals = [row[_reflect(x + k - pad, width)] for k in range(window)]
    r, high, sentinel = dt(radius), dt(num_bins - 1), dt(num_bins)
    taken = [False] * window
    clusters: list[list[int]] = []
    for i in range(window):
        left = [dt(0) if taken[j] else vals[j] for j in range(window)]
        start = row[x] if i == 0 else max(left)
        low0 = max(start - r, dt(1e-6))
        top0 = min(start + r, high)
        member = [j for j in range(window) if left[j] > low0 and left[j] < top0]
        while True:
            lo = min((left[j] for j in member), default=sentinel)
            hi = max((left[j] for j in member), default=dt(0))
            new = [j for j in range(window) if left[j] > max(lo - r, dt(0)) and left[j] < min(hi + r, high)]
            if new == member:
                break
            member = new
        for j in member:
            taken[j] = True
        clusters.append(member)
    n = [len(c) for c in clusters]
    share = (1.0 - center_weight) / max(sum(n) - 1, 1)
    w = [share * k for k in n]
    w[0] += center_weight - share
    tie = False
    if top_k is not None and top_k < window:
        order = sorted(range(window), key=lambda k: -w[k])
        cut = w[order[top_k - 1]]
        tie = cut > 0 and sum(1 for v in w if v == cut) > sum(1 for k in order[:top_k] if w[k] == cut)
        keep = set(order[:top_k])
        w = [v if k in keep else 0.0 for k, v in enumerate(w)]
    total = max(sum(w), 1.0)
    w = [v / total for v in w]
    mu = [float(row[x])] + [
        float(sum(float(vals[j]) for j in c) / len(c)) if c else 0.0 for c in clusters[1:]
    ]
    return w, mu, tie


def ref_adl_dense(
    disp: np.ndarray, num_bins: int, *, window: int = 9, radius: float = 3.0,
    center_weight: float = 0.8, scale: float = 0.8, top_k: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The release's dense target (B, D, H, W) in float64 and its valid pixels (B, H, W): the
    label's pixels with ``0 < disp < D`` whose ``top_k`` cut was not decided by a tie."""
    b, h, w = disp.shape
    valid = np.isfinite(disp) & (disp > 0) & (disp < num_bins)
    lab = np.where(valid, disp, 0).astype(disp.dtype)
    out = np.zeros((b, num_bins, h, w))
    bins = np.arange(num_bins, dtype=np.float64)
    for i in range(b):
        for y in range(h):
            for x in range(w):
                if not valid[i, y, x]:
                    continue
                wk, mu, tie = ref_adl_pixel(
                    lab[i, y], x, num_bins, window=window, radius=radius, center_weight=center_weight, top_k=top_k
                )
                if tie:
                    valid[i, y, x] = False
                    continue
                for weight, m in zip(wk, mu, strict=True):
                    if weight > 0:
                        e = np.exp(-np.abs(bins - m) / scale)
                        out[i, :, y, x] += weight * e / e.sum()
    return out, valid


def release_loss_reference(dense: np.ndarray, valid: np.ndarray, prob: np.ndarray) -> float:
    """The release's loss on its target: ``-sum(GT * log(p + 1e-30)) / valid pixels``."""
    n = int(valid.sum())
    logp = np.log(prob.astype(np.float64) + 1e-30)
    return -float((dense * logp * valid[:, None]).sum()) / max(n, 1) if n else math.nan
