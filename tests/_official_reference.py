"""Per-pixel references of the ``preset="official"`` rules, written from the release's documented
behaviour (xxxupeng/MIDAS at 98b5a0f, ``generation.py``) with the documented deviations; shared
by tests/test_official.py and tests/test_target.py.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def ref_split_pixel(p: np.ndarray, eps: float, rounds: int) -> np.ndarray:
    """Official mode split of one pixel (D,), our rules; (rounds, 3) in float64."""
    dt = p.dtype.type
    num = p.shape[0]
    e = dt(eps)
    diff = np.empty_like(p)
    diff[0] = p[0]
    diff[1:] = p[1:] - p[:-1]  # in the input dtype, like the release
    edge = np.zeros(num, dtype=bool)
    for d in range(num - 1):
        edge[d] = (diff[d] < e and diff[d + 1] > e) or (diff[d] < -e and diff[d + 1] > -e)
    edge[0] = True
    edge[num - 1] = True
    rem = p.astype(np.float64)
    out = np.tile(np.array([0.0, 0.0, 1.0]), (rounds, 1))
    for k in range(rounds):
        a = int(np.argmax(rem))  # first maximum
        if a == num - 1:  # deviation: the peak at D-1 keeps its mode
            left = [d for d in range(num - 1) if edge[d]]
            lo, hi = (left[-1] if left else 0), num - 1
        else:
            lo = max(d for d in range(a + 1) if edge[d])
            hi = min(d for d in range(a + 1, num) if edge[d])
        seg = rem[lo : hi + 1]
        idx = np.arange(lo, hi + 1, dtype=np.float64)
        w = seg.sum()
        if w >= eps:
            mu = (seg * idx).sum() / w
            out[k] = (w, mu, (seg * np.abs(idx - mu)).sum() / w)
        rem[lo : hi + 1] = 0.0
    return out


def ref_split(prob: torch.Tensor, eps: float = 1e-3, rounds: int = 5) -> np.ndarray:
    x = prob.numpy()
    b, _, h, w = x.shape
    out = np.zeros((b, rounds, 3, h, w))
    for i in range(b):
        for r in range(h):
            for c in range(w):
                out[i, :, :, r, c] = ref_split_pixel(x[i, :, r, c], eps, rounds)
    return out


def ref_cluster_pixel(
    pts: np.ndarray, label: float, *, radius=3.0, min_pts=2, lw=1.0, ls=0.8, reps=3, rounds=5
) -> np.ndarray:
    """Official clustering of one pixel: pts (N, 3) member slots, our rules; (rounds, 3)."""
    out = np.tile(np.array([0.0, 0.0, 1.0]), (rounds, 1))
    if not math.isfinite(label):
        return out
    keep = pts[:, 0] > 0  # deviation: empty slots never join
    w = np.concatenate([pts[keep, 0], [lw]])
    mu = np.concatenate([pts[keep, 1], [label]])
    b = np.concatenate([pts[keep, 2], [ls]])
    mult = np.concatenate([np.ones(int(keep.sum())), [float(reps)]])
    alive = np.ones(len(w), dtype=bool)
    for k in range(rounds):
        if not alive.any():
            break
        cand = np.where(alive, w, -np.inf)
        seed = int(np.argmax(cand))  # first in input order on ties (members, then label)
        chain = np.zeros(len(w), dtype=bool)
        chain[seed] = True
        while True:  # interval growth over all points, like the release
            lo, hi = mu[chain].min() - radius, mu[chain].max() + radius
            new = (mu >= lo) & (mu <= hi)
            if (new == chain).all():
                break
            chain = new
        count = mult[chain].sum()
        if count >= min_pts:
            out[k] = (
                (mult * w * alive)[chain].sum() / count,
                (mult * mu)[chain].sum() / count,
                (mult * b)[chain].sum() / count,
            )
        alive &= ~chain
    return out


def ref_cluster(modes: torch.Tensor, disp: torch.Tensor, **kw) -> np.ndarray:
    m = modes.double().numpy()
    lab = disp.double().numpy()
    bsz, _, _, h, w = m.shape
    rounds = kw.get("rounds", 5)
    out = np.zeros((bsz, rounds, 3, h, w))
    for i in range(bsz):
        for r in range(h):
            for c in range(w):
                out[i, :, :, r, c] = ref_cluster_pixel(m[i, :, :, r, c], lab[i, r, c], **kw)
    return out
