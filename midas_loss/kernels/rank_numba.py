"""Algorithm 1's extraction order in the compiled kernels (internal API; needs numba).

The loop extracts a pixel's peaks highest first, ties to the smaller bin (``argmax`` returns
the first maximum); :func:`_rank_peaks` gives that order, or its first K places, for the peaks
that :func:`~midas_loss.kernels.modes_numba._block_modes` lists in bin order.
"""

from __future__ import annotations

from .runtime import njit

__all__: list[str] = []  # internal API


@njit(inline="always")
def _merge_sort_descending(key, n, order, spare):  # pragma: no cover - compiled
    """``order[:n]``: the indices 0..n-1 by ``key`` descending, ties in index order (a stable
    bottom-up merge sort, O(n log n); ``spare`` is scratch of at least n entries)."""
    for i in range(n):
        order[i] = i
    src = order
    dst = spare
    in_order = True  # whether ``src`` is ``order``
    width = 1
    while width < n:
        for i in range(0, n, 2 * width):
            mid = min(i + width, n)
            end = min(i + 2 * width, n)
            a = i
            c = mid
            for o in range(i, end):
                if c < end and (a >= mid or key[src[c]] > key[src[a]]):
                    dst[o] = src[c]
                    c += 1
                else:
                    dst[o] = src[a]
                    a += 1
        src, dst = dst, src
        in_order = not in_order
        width *= 2
    if not in_order:
        for i in range(n):
            order[i] = src[i]


@njit(inline="always")
def _rank_peaks(key, n, nk, order, spare):  # pragma: no cover - compiled
    """``order[:nk]``: the first ``nk`` of the indices 0..n-1 by ``key`` descending, ties in
    index order (Algorithm 1's extraction order). Ranks by counting (branch-free) for few
    peaks; for many, a stable insertion sort of the first ``nk`` places when that is short,
    else a merge sort (the order is unique, so the three agree)."""
    if n <= 32:
        for i in range(n):
            ki = key[i]
            r = 0
            for i2 in range(n):
                kj = key[i2]
                r += (kj > ki) | ((kj == ki) & (i2 < i))
            if r < nk:
                order[r] = i
    elif nk <= 8:
        for i0 in range(n):
            v = key[i0]
            i = min(i0, nk)
            while i > 0 and key[order[i - 1]] < v:
                if i < nk:
                    order[i] = order[i - 1]
                i -= 1
            if i < nk:
                order[i] = i0
    else:
        _merge_sort_descending(key, n, order, spare)
