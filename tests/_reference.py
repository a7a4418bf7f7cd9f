"""Plain per-pixel reference implementations written from the paper (test helpers).

Deliberately naive: Python loops over pixels and bins, numpy arithmetic, scikit-learn's DBSCAN.
"""

from __future__ import annotations

import functools

import numpy as np


def algorithm1(
    p: np.ndarray, eps: float = 1e-3, sigma: float = 1e-3, sub=None
) -> list[tuple[float, float, float]]:
    """Algorithm 1 of MIDAS, literally, on one pixel's distribution (1-D array).

    ``sub(a, b)`` computes ``a - b`` (default: numpy in the array's dtype); pass one that rounds
    like another dtype to emulate its arithmetic. Memoized without ``sub`` (a test's torch and
    numba cases draw the same inputs).
    """
    if sub is None:
        arr = np.ascontiguousarray(p)
        return list(_algorithm1(arr.tobytes(), arr.dtype.str, float(eps), float(sigma)))
    return _algorithm1_loop(p, eps, sigma, sub)


@functools.lru_cache(maxsize=1 << 16)
def _algorithm1(data: bytes, dtype: str, eps: float, sigma: float) -> tuple[tuple[float, float, float], ...]:
    return tuple(_algorithm1_loop(np.frombuffer(data, dtype=dtype), eps, sigma, lambda a, b: a - b))


def _algorithm1_loop(p: np.ndarray, eps: float, sigma: float, sub) -> list[tuple[float, float, float]]:
    p = np.array(p, copy=True)
    modes = []
    while p.max() > eps:
        m = int(np.argmax(p))
        left = right = m
        while left - 1 >= 0 and sub(p[left], p[left - 1]) > sigma:
            left -= 1
        while right + 1 <= p.shape[0] - 1 and sub(p[right], p[right + 1]) > sigma:
            right += 1
        modes.append(interval_stats(p[left : right + 1], left))
        p[left : right + 1] = 0
    return modes


def interval_stats(seg: np.ndarray, first: int) -> tuple[float, float, float]:
    """The paper's (w, mu, b) of the bins ``seg`` starting at bin ``first``, in exact rational
    arithmetic, each rounded once to float64: w = sum p, mu = sum p d / w,
    b = sum p |d - mu| / w.

    Every value is an integer multiple of a common power of two, so the sums are Python
    integers and each result is one correctly rounded integer division.
    """
    ratios = [float(v).as_integer_ratio() for v in seg]
    scale = max(den for _, den in ratios)  # powers of two
    num = [n * (scale // den) for n, den in ratios]  # p_i = num_i / scale, exactly
    w = sum(num)
    a = sum(n * (first + i) for i, n in enumerate(num))  # mu = a / w
    spread = sum(n * abs((first + i) * w - a) for i, n in enumerate(num))  # b = spread / w**2
    return w / scale, a / w, spread / (w * w)


def find_modes_reference(vol: np.ndarray, eps: float = 1e-3, sigma: float = 1e-3, max_modes=None, sub=None):
    """Algorithm 1 over a (B, D, H, W) array; returns (B, K, 3, H, W) float64, K as find_modes."""
    b_, _, h_, w_ = vol.shape
    per = {}
    for b in range(b_):
        for y in range(h_):
            for x in range(w_):
                per[b, y, x] = algorithm1(vol[b, :, y, x], eps, sigma, sub)
    k = max_modes if max_modes is not None else max((len(v) for v in per.values()), default=0)
    out = np.zeros((b_, k, 3, h_, w_))
    out[:, :, 2] = 1
    for (b, y, x), modes in per.items():
        for i, (w, mu, s) in enumerate(modes[:k]):
            out[b, i, :, y, x] = (w, mu, s)
    return out


def cluster_reference(
    points: list[tuple[float, float, float]],
    label: float,
    num_bins: int,
    radius: float = 3.0,
    min_pts: int = 2,
    label_weight: float = 1.0,
    label_scale: float = 0.8,
    drop_noise: bool = True,
) -> list[tuple[float, float, float]]:
    """The paper's fusion for one pixel with scikit-learn's DBSCAN.

    ``points`` are the member modes (w, mu, b) in member order; points with w <= 0 are ignored.
    Returns the fused clusters, label cluster first, then by descending total weight (ties:
    smaller mean mu first). Memoized: a test's torch and numba cases draw the same inputs
    (tests/conftest.py) and share the result.
    """
    return list(
        _cluster_reference(
            tuple(tuple(float(v) for v in p) for p in points), float(label), int(num_bins), float(radius),
            int(min_pts), float(label_weight), float(label_scale), bool(drop_noise),
        )
    )


@functools.lru_cache(maxsize=1 << 16)
def _cluster_reference(
    points: tuple[tuple[float, float, float], ...],
    label: float,
    num_bins: int,
    radius: float,
    min_pts: int,
    label_weight: float,
    label_scale: float,
    drop_noise: bool,
) -> tuple[tuple[float, float, float], ...]:
    from sklearn.cluster import DBSCAN

    if not np.isfinite(label) or not (0 <= label < num_bins):
        return ()
    pts = [p for p in points if p[0] > 0] + [(label_weight, label, label_scale)]
    arr = np.array(pts, dtype=np.float64)
    labels = DBSCAN(eps=radius, min_samples=min_pts).fit(arr[:, 1:2]).labels_
    label_idx = len(pts) - 1
    groups: dict[int, list[int]] = {}
    for i, c in enumerate(labels):
        if c >= 0:
            groups.setdefault(int(c), []).append(i)
        elif i == label_idx or not drop_noise:
            groups[-1 - i] = [i]
    fused = []
    for members in groups.values():
        sub = arr[members]
        mean = sub.mean(0)
        is_label = label_idx in members
        if is_label:
            mean[1] = label
        fused.append((is_label, sub[:, 0].sum(), mean))
    fused.sort(key=lambda t: (not t[0], -t[1], t[2][1]))
    return tuple(tuple(float(v) for v in t[2]) for t in fused)
