"""Mode separation of a probability volume: Algorithm 1 of MIDAS, vectorized.

The paper's loop, per pixel, with ``p`` a distribution over bins d = 0..D-1::

    while max(p) > eps:
        l = r = argmax(p)                                  # first index of the maximum
        while l-1 >= 0   and p[l] - p[l-1] > sigma: l -= 1
        while r+1 <= D-1 and p[r] - p[r+1] > sigma: r += 1
        w = sum(p[l..r]); mu = sum(p[d] / w * d); b = sum(p[d] / w * |d - mu|)
        emit (w, mu, b); p[l..r] = 0

How it is computed here without the loop
----------------------------------------
Call the edge (i, i+1) *ascending* when ``p[i+1] - p[i] > sigma`` and *descending* when
``p[i] - p[i+1] > sigma``. A left walk crosses ascending edges only, a right walk descending
edges only. Call bin m a *peak* when its left edge is not descending and its right edge is not
ascending (bins 0 and D-1 lack that edge), and ``p[m] > eps``. Then, for ``sigma >= 0``:

1. Every extraction starts at a peak, and every peak starts exactly one extraction: a bin that
   is not a peak has a strictly higher neighbour it can be reached from, and the walk from the
   top of that slope takes it along; a peak can never be taken along by another walk, because
   walks cross only ascending (leftwards) or descending (rightwards) edges and a peak has neither
   on the relevant side.
2. So the extraction order is the peaks sorted by value, descending, ties to the smaller index
   (``argmax`` returns the first maximum).
3. The walk from peak m covers its *hill* ``[L(m), R(m)]``: the run of ascending edges ending at
   m and the run of descending edges starting at m, both computed once on the original
   distribution (zeroed bins would stop a walk at the same place or one bin further, into a
   bin that has no mass left, which changes nothing).
4. Two hills overlap in at most one bin, a strict valley ``v = R(c) = L(a)`` between peaks
   c < a; it belongs to whichever of the two is extracted first. Because every peak ranked
   before a kept peak is kept too, this is decided among the kept peaks alone.
5. The kept intervals are disjoint, so ``w``, ``mu`` and ``b`` are direct float64 sums over
   each interval's own bins (one scatter-add over all bins, see :func:`_interval_stats`),
   relative to the mode's peak bin; ``b`` splits the interval at ``floor(mu)``. A one-bin
   mode is exactly ``(p_m, m, 0)``: DBSCAN's ``|mu_i - mu_j| <= radius`` meets such integer
   spacings all the time, so ``mu`` must not carry the rounding of a pixel-wide sum.

The edge and peak tests are done in the input's dtype (as the loop on that array would); the
sums in float64. Results match the loop to float64 rounding (tests compare with a plain numpy
implementation of the loop on adversarial and random volumes).

Notes on the literal rule
-------------------------
With ``sigma = 1e-3`` a wide, smooth-topped peak whose top descends by less than ``sigma`` per
bin is cut into several modes: each flat edge stops the walk. ``sigma = 0`` gives pure
valley-to-valley modes (only exactly flat edges stop a walk). Noisy volumes produce many tiny
one-bin modes in their tails; use ``max_modes`` to keep the strongest (extraction order is
strength order, so a cap keeps exactly the first ``max_modes`` modes the loop would emit).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .core.checks import (
    check_number,
    check_optional_int,
    check_volume,
    check_volume_values,
)
from .core.dtypes import index_dtype
from .core.schedule import device_schedule
from .core.slots import EMPTY_SLOT, empty_params, pad_slots
from .kernels import chunks
from .kernels.runtime import Backend, use_numba
from .kernels.scan import (
    pack_order_key,
    running_max,
    running_min_reversed,
    unpack_order_index,
)

__all__ = ["count_modes", "find_modes"]

def _edges(x: Tensor, sigma: float) -> tuple[Tensor, Tensor]:
    """Ascending / descending edge flags (B, D-1, h, W) in the input dtype's arithmetic."""
    diff = x[:, 1:] - x[:, :-1]
    return diff > sigma, diff < -sigma


def _peaks(x: Tensor, asc: Tensor, desc: Tensor, eps: float) -> Tensor:
    """Peak flags (B, D, h, W): left edge not descending, right edge not ascending, p > eps."""
    peak = x > eps
    peak[:, 1:] &= ~desc
    peak[:, :-1] &= ~asc
    return peak


def _row_chunks(b: int, d: int, h: int, w: int, device: torch.device) -> list[tuple[int, int]]:
    """Row ranges of a (B, D, H, W) volume (B may count every member's images) for the torch
    code. On a CPU: at most :data:`~midas_loss.kernels.chunks.MODES_ELEMENTS` volume elements
    and at most 1 / :data:`~midas_loss.kernels.chunks.MODES_MIN_CHUNKS` of the volume (cache
    sized). On the accelerator's schedule: at most
    :data:`~midas_loss.kernels.chunks.MODES_DEVICE_ELEMENTS` (few chunks, few launches)."""
    if device_schedule(device):
        budget = chunks.MODES_DEVICE_ELEMENTS
    else:
        budget = min(chunks.MODES_ELEMENTS, max(b * d * w, (b * d * h * w) // chunks.MODES_MIN_CHUNKS))
    return chunks.row_ranges(h, chunks.rows_per_chunk(b * d * w, budget, h))


def _order_peaks(x: Tensor, peak: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Indices (B, k, h, W) of the first ``k`` peaks in extraction order, and their validity."""
    d = x.shape[1]
    kk = min(k, d)
    if x.dtype == torch.float64:
        # No room to pack a float64 with its index: a stable sort keeps index order on ties.
        key = torch.where(peak, x, torch.full_like(x, -1.0))
        val, idx = torch.sort(key, dim=1, descending=True, stable=True)
        idx, valid = idx[:, :kk], val[:, :kk] >= 0
    else:
        bins = torch.arange(d, device=x.device).view(1, d, 1, 1)
        key = pack_order_key(x, bins, peak, d)
        top = torch.topk(key, kk, dim=1, sorted=True).values
        idx, valid = unpack_order_index(top, d), top >= 0
    if kk < k:
        pad = (0, 0, 0, 0, 0, k - kk)
        idx = torch.nn.functional.pad(idx, pad)
        valid = torch.nn.functional.pad(valid, pad)
    return torch.where(valid, idx, torch.zeros_like(idx)), valid


def _chunk_modes(x: Tensor, eps: float, sigma: float, k: int | None) -> Tensor:
    """Modes of one chunk; ``k=None`` keeps all of them (K = the chunk's largest count)."""
    b, d, h, w = x.shape
    out_dtype = torch.promote_types(x.dtype, torch.float32)
    asc, desc = _edges(x, sigma)
    peak = _peaks(x, asc, desc, eps)
    if k is None:
        k = int(peak.sum(1).amax()) if peak.numel() else 0
    if k == 0:
        return empty_params(b, 0, h, w, dtype=out_dtype, device=x.device)

    # Hill ends: last bin <= i that starts an ascending run, first bin >= i that ends a
    # descending run.
    itype = index_dtype(d)
    bins = torch.arange(d, device=x.device, dtype=itype).view(1, d, 1, 1)
    left = bins.expand(b, d, h, w).clone()
    left[:, 1:].masked_fill_(asc, 0)
    left = running_max(left, 1)
    right = bins.expand(b, d, h, w).clone()
    right[:, :-1].masked_fill_(desc, d - 1)
    right = running_min_reversed(right, 1)
    del asc, desc

    idx, valid = _order_peaks(x, peak, k)
    del peak
    lo = left.gather(1, idx).to(torch.int64)
    hi = right.gather(1, idx).to(torch.int64)
    del left, right
    lo, hi = _claim_valleys(lo, hi, valid, d)
    return _interval_stats(x, idx, lo, hi, valid).to(out_dtype)


def _claim_valleys(lo: Tensor, hi: Tensor, valid: Tensor, d: int) -> tuple[Tensor, Tensor]:
    """Hill ends (B, k, h, W) with each shared valley given to the peak extracted first.

    Among peaks, hill ends are unique (a peak cannot lie inside another peak's ascending or
    descending run), so a map from bin to the rank of the kept hill ending there, built by one
    scatter, finds for every hill the neighbour that shares its end and whether it ranks earlier.
    """
    b, k, h, w = lo.shape
    rank = torch.arange(k, device=lo.device).view(1, k, 1, 1).expand(b, k, h, w)
    dump = torch.full_like(lo, d)  # bin d: where unused slots write (never read back)
    late = torch.full_like(lo, k)
    ends = torch.full((2, b, d + 1, h, w), k, dtype=torch.int64, device=lo.device)
    ends[0].scatter_(1, torch.where(valid, hi, dump), torch.where(valid, rank, late))  # rank by right end
    ends[1].scatter_(1, torch.where(valid, lo, dump), torch.where(valid, rank, late))  # rank by left end
    lost_lo = valid & (ends[0].gather(1, lo) < rank)
    lost_hi = valid & (ends[1].gather(1, hi) < rank)
    return lo + lost_lo.to(torch.int64), hi - lost_hi.to(torch.int64)


def _interval_stats(x: Tensor, idx: Tensor, lo: Tensor, hi: Tensor, valid: Tensor) -> Tensor:
    """(w, mu, b) of each kept mode from direct float64 sums over its own interval.

    The intervals ``[lo, hi]`` of a pixel's kept modes are disjoint, so every bin has at most
    one owner: the mode whose interval starts at the last interval start at or before it (a
    running maximum), if the bin is not past that mode's end. One ``scatter_add`` per pass then
    sums each mode's bins, on the CPU in bin order (as a loop from ``lo`` to ``hi`` would).
    Sums run relative to the mode's peak bin ``m``: ``w = sum p``, ``w1 = sum (d - m) p``,
    ``mu = m + w1 / w``; a second pass splits the interval at ``m + floor(w1 / w)`` for
    ``b = sum p |d - mu| / w``. A one-bin mode is thus exactly ``(p_m, m, 0)``, and every sum
    is rounded relative to its own interval's mass, not the pixel's.

    Shape:
        - x: (B, D, h, W)
        - idx, lo, hi, valid: (B, k, h, W) (peak bins, interval ends, slot in use)
        - output: (B, k, 3, h, W) float64, unused slots (0, 0, 1)
    """
    b, d, h, w = x.shape
    k = idx.shape[1]
    dev = x.device
    rank = torch.arange(k, device=dev).view(1, k, 1, 1)
    bins = torch.arange(d, device=dev).view(1, d, 1, 1)
    # Owner of each bin: interval starts encoded as bin * (k + 1) + rank, carried right.
    starts = torch.full((b, d + 1, h, w), -1, dtype=torch.int64, device=dev)
    starts.scatter_(1, torch.where(valid, lo, d), torch.where(valid, lo * (k + 1) + rank, -1))
    code = running_max(starts[:, :d], 1)
    del starts
    owner = torch.remainder(code.clamp_min(0), k + 1)
    inside = (code >= 0) & (bins <= hi.gather(1, owner))
    del code
    off = bins - idx.gather(1, owner)  # d - m of the owner's peak
    slot = torch.where(inside, owner, k)  # slot k collects the bins no mode owns
    sums = x.new_empty((b, d, 2, h, w), dtype=torch.float64)  # (p, (d - m) p) per bin
    sums[:, :, 0] = x
    torch.mul(sums[:, :, 0], off, out=sums[:, :, 1])

    acc = sums.new_zeros(b, k + 1, 2, h, w)
    acc.scatter_add_(1, slot.unsqueeze(2).expand_as(sums), sums)
    w0, w1 = acc[:, :k, 0], acc[:, :k, 1]
    safe_w = torch.where(valid, w0, 1.0)  # w >= p_m > eps >= 0 for every kept mode
    mu_r = w1 / safe_w
    mu = idx.to(torch.float64) + mu_r
    # Bins with d - m <= floor(mu - m) go left (slot), the others right (slot + k + 1): split
    # relative to the peak, so a mu that rounds onto a bin from below still puts that bin right.
    right = inside & (off > mu_r.floor().to(torch.int64).gather(1, owner))
    del owner, off, inside
    slot.add_(right.to(torch.int64), alpha=k + 1)
    acc = sums.new_zeros(b, 2 * (k + 1), 2, h, w)
    acc.scatter_add_(1, slot.unsqueeze(2).expand_as(sums), sums)
    l0, l1 = acc[:, :k, 0], acc[:, :k, 1]
    r0, r1 = acc[:, k + 1 : 2 * k + 1, 0], acc[:, k + 1 : 2 * k + 1, 1]
    spread = (mu_r * l0 - l1) + (r1 - mu_r * r0)
    scale = (spread / safe_w).clamp_min(0.0)
    return torch.stack(
        [
            torch.where(valid, w0, EMPTY_SLOT[0]),
            torch.where(valid, mu, EMPTY_SLOT[1]),
            torch.where(valid, scale, EMPTY_SLOT[2]),
        ],
        dim=2,
    )


def _check_thresholds(eps: float, sigma: float) -> None:
    check_number("eps", eps, minimum=0.0)
    check_number("sigma", sigma, minimum=0.0)


def find_modes(
    prob: Tensor,
    *,
    eps: float = 1e-3,
    sigma: float = 1e-3,
    max_modes: int | None = None,
    check_values: bool = True,
    backend: Backend = "auto",
) -> Tensor:
    """Separate each pixel's distribution into modes (Algorithm 1 of MIDAS).

    Exactly the paper's loop (see the module docstring), vectorized over all pixels and
    processed in row chunks of about :data:`midas_loss.kernels.chunks.MODES_ELEMENTS` volume
    elements; or, on a CPU with numba installed, a compiled kernel over blocks of pixels (the
    same rules, faster, and no work space beyond the output and per-row scratch).

    Args:
        prob: Probability volume over disparity bins d = 0..D-1. It need not be normalised;
            it must be finite and non-negative.
        eps: The loop stops when the remaining peak is ``<= eps``.
        sigma: A walk continues while the distribution descends by more than ``sigma`` per bin.
        max_modes: Keep only the first ``max_modes`` modes of each pixel (extraction order,
            i.e. the strongest peaks). The output then has exactly ``K = max_modes`` slots.
            ``None`` keeps every mode; ``K`` is then the largest count over all pixels.
        check_values: Validate finiteness and signs (one device sync; the compiled CPU kernel
            tests them as it reads the volume). Turn off in hot loops where the volume is
            known to be valid.
        backend: ``"auto"``: the compiled numba kernel for float32/float64 CPU volumes when
            numba is installed (``pip install "midas-loss[fast]"``), else the vectorized torch
            code. ``"torch"`` or ``"numba"`` force one (``"numba"`` raises where it cannot
            run). Both give the same modes; on CPU the same bits (the kernel sums each mode's
            own interval directly in float64, relative to its peak bin and in bin order, as
            the torch code's ``_interval_stats`` does, and evaluates the same formulas).

    Returns:
        Mode parameters, channels (w, mu, b) in extraction order; unused slots are (0, 0, 1).
        float32 for float16/bfloat16 input (mu needs more than half precision), else the
        input's dtype; on the input's device.

    Raises:
        TypeError: ``prob`` is not a floating tensor.
        ValueError: wrong rank, NaN/inf or negative values, negative ``eps``/``sigma``, an
            unknown ``backend`` or ``backend="numba"`` where it cannot run.

    Shape:
        - prob: (B, D, H, W)
        - output: (B, K, 3, H, W)

    Example:
        >>> p = torch.tensor([0.0, 0.2, 0.6, 0.2, 0.0]).view(1, 5, 1, 1)
        >>> find_modes(p)[0, :, :, 0, 0]
        tensor([[1.0000, 2.0000, 0.4000]])
    """
    prob = check_volume("prob", prob, check_values=False)
    _check_thresholds(eps, sigma)
    max_modes = check_optional_int("max_modes", max_modes, minimum=1)
    if use_numba(backend, prob):
        from .kernels.modes_numba import find_modes_numba

        # The kernels check the values as they read them.
        return find_modes_numba(prob, eps, sigma, max_modes, check="prob" if check_values else None)
    if check_values:
        check_volume_values("prob", prob)
    b, d, h, w = prob.shape
    parts = [_chunk_modes(prob[:, :, r0:r1], eps, sigma, max_modes) for r0, r1 in _row_chunks(b, d, h, w, prob.device)]
    out_dtype = torch.promote_types(prob.dtype, torch.float32)
    if not parts:
        return empty_params(b, max_modes or 0, h, w, dtype=out_dtype, device=prob.device)
    k = max(p.shape[1] for p in parts)
    return torch.cat([pad_slots(p, k) for p in parts], dim=3)


def count_modes(
    prob: Tensor, *, eps: float = 1e-3, sigma: float = 1e-3, backend: Backend = "auto"
) -> Tensor:
    """Number of modes Algorithm 1 finds at each pixel (without computing them).

    Args:
        prob: Probability volume.
        eps: Peak threshold, as in :func:`find_modes`.
        sigma: Descent threshold, as in :func:`find_modes`.
        backend: As in :func:`find_modes`.

    Returns:
        int64 counts.

    Shape:
        - prob: (B, D, H, W)
        - output: (B, H, W)
    """
    prob = check_volume("prob", prob, check_values=False)
    _check_thresholds(eps, sigma)
    if use_numba(backend, prob):
        from .kernels.modes_numba import count_modes_numba

        return count_modes_numba(prob, eps, sigma, check="prob")  # checked as it is read
    check_volume_values("prob", prob)
    b, d, h, w = prob.shape
    counts = []
    for r0, r1 in _row_chunks(b, d, h, w, prob.device):
        x = prob[:, :, r0:r1]
        asc, desc = _edges(x, sigma)
        counts.append(_peaks(x, asc, desc, eps).sum(1))
    return torch.cat(counts, dim=1) if counts else prob.new_zeros(b, 0, w, dtype=torch.int64)
