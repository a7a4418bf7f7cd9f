"""Row-chunk rendering of Laplacian mixtures over disparity bins (internal API).

The machinery behind :func:`midas_loss.mixture.render_mixture` and the fused mixture CE
(:mod:`midas_loss.kernels.mixture_ce`): the closed-form log normaliser of one discrete Laplacian
(:func:`log_normalizer_inside`), the per-slot coefficients (:func:`mixture_coefficients`), the
reusable work space (:class:`Workspace`), one row chunk's rendering (:func:`render_rows`, or
:func:`render_chunk` on the accelerator's schedule) and the row-chunk runner that spreads chunks
over worker threads on CPU (:func:`for_chunks`). The numerics are described in
:mod:`midas_loss.mixture`.

Every function here dispatches a fixed number of operations (kernel launches on an accelerator)
whatever the sizes: the coefficients about 40, a chunk's rendering 6.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch import Tensor

from ..core.schedule import device_schedule
from . import chunks

__all__ = [
    "Workspace",
    "active_slots",
    "bin_grid",
    "default_chunk_elements",
    "exp_floor",
    "for_chunks",
    "log1mexp",
    "log_normalizer_inside",
    "mixture_coefficients",
    "render_chunk",
    "render_rows",
    "render_rows_per_chunk",
    "slot_channels",
]


def log1mexp(x: Tensor) -> Tensor:
    """``log(1 - exp(-x))`` for ``x >= 0`` (``-inf`` at 0: an empty geometric series).

    ``log(-expm1(-x))`` is accurate to the last bit for small ``x``; for large ``x`` its
    absolute error is below the dtype's epsilon, which is all the sums it enters (in log space)
    need. ``x`` is capped at 50 (the value is then ``-exp(-x) > -2e-22``, i.e. 0 to that
    precision) to keep ``expm1`` off its slow path for huge arguments; ``torch.log1p`` is not
    used because it is not vectorised on CPU.

    Shape:
        - x: any
        - output: same as ``x``
    """
    return x.clamp_max(50.0).neg_().expm1_().neg_().log_()


def log_normalizer_inside(mu_c: Tensor, inv_b: Tensor, num_bins: int) -> Tensor:
    """``log Z`` for ``mu_c`` in ``[0, D-1]``, from two geometric series split at ``floor(mu_c)``.

    Bins ``0..m`` (``m = floor(mu_c)``, ``m + 1`` of them) lie at distances ``f, f+1, ..`` left of
    ``mu_c`` (``f = mu_c - m``), bins ``m+1..D-1`` (``D-1-m``) at ``1-f, 2-f, ..`` right of it::

        Z = e^{-f/b} (1 - r^{m+1}) / (1 - r) + e^{-(1-f)/b} (1 - r^{D-1-m}) / (1 - r),  r = e^{-1/b}

    The three ``log(1 - r^n)`` are taken in one pass over a stacked tensor (21 operations in
    all: what an accelerator launches does not depend on the sizes).
    """
    m = torch.floor(mu_c)
    f = mu_c - m
    n_left, n_right = (m + 1.0) * inv_b, ((num_bins - 1.0) - m) * inv_b
    if inv_b.shape != n_left.shape:  # mu_c and inv_b broadcast (shapes only)
        inv_b = inv_b.expand_as(n_left)
    n_inv_b = torch.stack((inv_b, n_left, n_right))
    log_den, log_n_left, log_n_right = log1mexp(n_inv_b).unbind(0)
    log_left = (log_n_left - f * inv_b) - log_den
    # n_right = 0 (mu_c in [D-1, D)) gives log(0) = -inf, an empty right half.
    log_right = (log_n_right - (1.0 - f) * inv_b) - log_den
    return torch.logaddexp(log_left, log_right)


def slot_channels(params: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The channels (w, mu, b) in ``dtype`` with NaN and infinities replaced by 0, and the mask
    of the inactive slots (B, K, H, W): ``w <= 0`` or a channel not finite.

    Four element-wise operations and a reduction over the channels, whatever the sizes (a
    finite value is the one that ``nan_to_num`` leaves unchanged).

    Shape:
        - params: (B, K, 3, H, W)
        - w, mu, b, inactive: (B, K, H, W)
    """
    p = params.to(dtype)
    q = p.nan_to_num(0.0, 0.0, 0.0)
    w, mu, b = q.unbind(2)
    inactive = torch.ne(q, p).any(2)
    inactive |= w <= 0
    return w, mu, b, inactive


def active_slots(params: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Split params into (w, mu, b) in ``dtype``, with inactive slots set to (0, 0, 1); also
    return the activity mask (B, K, H, W)."""
    w, mu, b, inactive = slot_channels(params, dtype)
    return (
        w.masked_fill(inactive, 0.0),
        mu.masked_fill(inactive, 0.0),
        b.masked_fill(inactive, 1.0),
        ~inactive,
    )


def mixture_coefficients(
    params: Tensor,
    num_bins: int,
    min_scale: float,
    dtype: torch.dtype,
    normalizer: Tensor | None = None,
    *,
    norm_range: tuple[float, float] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-slot rendering coefficients, each (B, K, H, W) in ``dtype``.

    Returns ``(mu_c, inv_b, log_c, total)`` such that the rendered mixture is
    ``sum_k exp(log_c_k - |d - mu_c_k| * inv_b_k)``, with ``log_c_k = log(w_k / N) - log Z_k``
    (``-inf`` for inactive slots, whose ``mu_c`` and ``inv_b`` are only finite) and ``N`` the
    pixel's normaliser: ``normalizer`` (positive wherever a slot is active), or the total active
    weight ``total`` (shape (B, H, W)) clamped to ``norm_range`` when given, else ``total``
    itself (the mixture then sums to 1 where ``total > 0``).

    About 40 operations whatever the sizes (:func:`log_normalizer_inside` is half of them).
    """
    w, mu, b, inactive = slot_channels(params, dtype)
    w = w.masked_fill(inactive, 0.0)
    total = w.sum(1)
    if normalizer is not None:
        norm = normalizer.to(dtype)
    else:
        norm = total if norm_range is None else total.clamp(*norm_range)
    inv_b = b.clamp_min(min_scale).reciprocal_()
    mu_c = mu.clamp(0.0, num_bins - 1.0)
    log_z = log_normalizer_inside(mu_c, inv_b, num_bins)
    tiny = torch.finfo(dtype).tiny
    log_w = torch.log(w.clamp_min(tiny)) - torch.log(norm.clamp_min(tiny)).unsqueeze(1)
    log_c = torch.sub(log_w, log_z, out=log_w).masked_fill_(inactive, float("-inf"))
    return mu_c, inv_b, log_c, total


def exp_floor(dtype: torch.dtype) -> float:
    """Smallest exponent passed to ``exp`` when rendering: -80 in float32, -700 in float64.

    ``exp`` of arguments below the normal range (about -87 in float32) takes a slow path on
    CPUs and yields subnormals that slow down every later operation, so each
    mode's log-density is clamped here first. Bins whose exact value is below
    ``exp(-80) ~ 1.8e-35`` (float32) therefore get that value instead; this is far below the
    float32 resolution of any probability that matters (the total added mass is at most
    ``K * D * 1.8e-35``). :func:`midas_loss.mixture.render_mixture` still returns exact zeros on pixels without
    weight."""
    return -700.0 if dtype == torch.float64 else -80.0


class Workspace:
    """Reusable buffers for row-chunk rendering: a (B, K, D, rows, W) scratch and a
    (B, D, rows, W) target, both contiguous prefixes of flat allocations made once."""

    def __init__(
        self,
        batch: int,
        k_modes: int,
        num_bins: int,
        rows: int,
        width: int,
        dtype: torch.dtype,
        device: torch.device,
    ) -> None:
        self.shape = (batch, k_modes, num_bins, rows, width)
        self._scratch = torch.empty(
            batch * k_modes * num_bins * rows * width, dtype=dtype, device=device
        )
        self._target = torch.empty(batch * num_bins * rows * width, dtype=dtype, device=device)
        self.grid = torch.arange(num_bins, dtype=dtype, device=device).view(1, 1, num_bins, 1, 1)

    def buffers(self, rows: int) -> tuple[Tensor, Tensor]:
        """The (B, K, D, rows, W) scratch and the (B, D, rows, W) target for ``rows`` rows."""
        b_, k, d, _, w = self.shape
        scratch = self._scratch[: b_ * k * d * rows * w].view(b_, k, d, rows, w)
        target = self._target[: b_ * d * rows * w].view(b_, d, rows, w)
        return scratch, target


def render_rows(
    mu_c: Tensor,
    inv_b: Tensor,
    log_c: Tensor,
    out: Tensor,
    scratch: Tensor,
    grid: Tensor,
) -> Tensor:
    """Render coefficient rows (B, K, h, W) into ``out`` (B, D, h, W).

    Each mode is ``exp(max(log_c - |d - mu_c| * inv_b, floor))`` (:func:`exp_floor`), all K at
    once in ``scratch`` (B, K, D, h, W), then summed over K into ``out``; the caller zeroes
    pixels without weight if it needs exact zeros there.

    Shape:
        - mu_c, inv_b, log_c: (B, K, h, W)
        - out: (B, D, h, W), written and returned
        - scratch: (B, K, D, h, W)
        - grid: (1, 1, D, 1, 1), ``arange(D)``
    """
    if mu_c.shape[1] == 0:
        return out.zero_()
    mu_c, inv_b, log_c = mu_c.unsqueeze(2), inv_b.unsqueeze(2), log_c.unsqueeze(2)
    torch.sub(grid, mu_c, out=scratch)
    scratch.abs_()
    torch.addcmul(log_c, scratch, inv_b, value=-1.0, out=scratch)
    scratch.clamp_min_(exp_floor(scratch.dtype)).exp_()
    return torch.sum(scratch, dim=1, out=out)


def render_chunk(mu_c: Tensor, inv_b: Tensor, log_c: Tensor, grid: Tensor) -> Tensor:
    """Render coefficient rows already unsqueezed at dim 2 into a new (B, D, h, W) tensor.

    The arithmetic of :func:`render_rows` (so the values are the same to the bit) in six
    operations, with a fresh (B, K, D, h, W) scratch: the accelerator's schedule, whose caching
    allocator makes reusing a work space pointless.

    Shape:
        - mu_c, inv_b, log_c: (B, K, 1, h, W)
        - grid: (1, 1, D, 1, 1), ``arange(D)``
        - output: (B, D, h, W)
    """
    scratch = torch.sub(grid, mu_c)
    scratch.abs_()
    torch.addcmul(log_c, scratch, inv_b, value=-1.0, out=scratch)
    return scratch.clamp_min_(exp_floor(scratch.dtype)).exp_().sum(1)


def bin_grid(num_bins: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``arange(D)`` shaped (1, 1, D, 1, 1), the bins :func:`render_rows` renders at."""
    return torch.arange(num_bins, dtype=dtype, device=device).view(1, 1, num_bins, 1, 1)


def default_chunk_elements(device: torch.device) -> int:
    """Default (B, K, D, rows, W) chunk size: :data:`midas_loss.kernels.chunks.RENDER_CPU_ELEMENTS`
    on CPU, :data:`midas_loss.kernels.chunks.RENDER_DEVICE_ELEMENTS` elsewhere."""
    return chunks.budget_for(device, chunks.RENDER_CPU_ELEMENTS, chunks.RENDER_DEVICE_ELEMENTS)


def render_rows_per_chunk(
    batch: int, k_modes: int, num_bins: int, width: int, height: int, chunk_elements: int
) -> int:
    """Rows per chunk so that a (B, K, D, rows, W) chunk has at most ``chunk_elements``
    elements (at least one row)."""
    return chunks.rows_per_chunk(batch * max(k_modes, 1) * num_bins * width, chunk_elements, height)


@functools.cache
def openmp() -> bool:
    """ATen runs on OpenMP, whose thread-count setting is per thread (see :func:`for_chunks`)."""
    return "parallel backend: OpenMP" in torch.__config__.parallel_info()


def for_chunks(
    height: int,
    rows: int,
    device: torch.device,
    make_state: Callable[[], Any],
    work: Callable[[Any, int, int], None],
) -> None:
    """Run ``work(state, r0, r1)`` over all row chunks of ``rows`` rows.

    On accelerators, or with one thread, in order on the calling thread. On CPU otherwise the
    chunks are pulled by ``torch.get_num_threads()`` worker threads, each with its own
    ``state = make_state()`` (work space) and running its operations single-threaded on its
    cache-sized chunks (the operations release the GIL). Compared with letting every operation
    split itself over the OpenMP threads, this removes one thread barrier per operation (tens
    per chunk), each of which costs a scheduling delay on a busy machine. Each worker sets its own thread count to 1
    (OpenMP's setting is per thread) and restores the process-wide default when it ends; the
    calling thread's setting is not touched. Only with ATen's OpenMP backend (the usual build);
    other backends run in order. ``work`` must write disjoint outputs per chunk."""
    ranges = chunks.row_ranges(height, rows)
    nthreads = torch.get_num_threads()
    workers = 1 if device_schedule(device) or not openmp() else min(nthreads, len(ranges))
    if workers <= 1:
        state = make_state()
        for r0, r1 in ranges:
            work(state, r0, r1)
        return
    pending = iter(ranges)
    lock = threading.Lock()

    def run() -> None:
        torch.set_num_threads(1)  # this thread's operations; the caller keeps its own
        try:
            with torch.no_grad():
                state = make_state()
                while True:
                    with lock:
                        item = next(pending, None)
                    if item is None:
                        return
                    work(state, *item)
        finally:
            torch.set_num_threads(nthreads)  # the default for threads started later

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="midas-loss") as pool:
        futures = [pool.submit(run) for _ in range(workers)]
        for f in futures:
            f.result()
