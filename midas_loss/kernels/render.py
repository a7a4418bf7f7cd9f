"""Row-chunk rendering of Laplacian mixtures over disparity bins (internal API).

The machinery behind :func:`midas_loss.mixture.render_mixture` and the fused mixture CE
(:mod:`midas_loss.kernels.mixture_ce`): the closed-form log normaliser of one discrete Laplacian
(:func:`log_normalizer_inside`), the per-slot coefficients (:func:`mixture_coefficients`), the
reusable work space (:class:`Workspace`), one row chunk's rendering (:func:`render_rows`) and the
row-chunk runner that spreads chunks over worker threads on CPU (:func:`for_chunks`). The
numerics are described in :mod:`midas_loss.mixture`.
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
    "default_chunk_elements",
    "exp_floor",
    "for_chunks",
    "log1mexp",
    "log_normalizer_inside",
    "mixture_coefficients",
    "render_rows",
    "render_rows_per_chunk",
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
    return torch.log(-torch.expm1(-x.clamp_max(50.0)))


def log_normalizer_inside(mu_c: Tensor, inv_b: Tensor, num_bins: int) -> Tensor:
    """``log Z`` for ``mu_c`` in ``[0, D-1]``, from two geometric series split at ``floor(mu_c)``.

    Bins ``0..m`` (``m = floor(mu_c)``, ``m + 1`` of them) lie at distances ``f, f+1, ..`` left of
    ``mu_c`` (``f = mu_c - m``), bins ``m+1..D-1`` (``D-1-m``) at ``1-f, 2-f, ..`` right of it::

        Z = e^{-f/b} (1 - r^{m+1}) / (1 - r) + e^{-(1-f)/b} (1 - r^{D-1-m}) / (1 - r),  r = e^{-1/b}
    """
    m = torch.floor(mu_c)
    f = mu_c - m
    n_left = m + 1.0
    n_right = (num_bins - 1.0) - m
    log_den = log1mexp(inv_b)
    log_left = -f * inv_b + log1mexp(n_left * inv_b) - log_den
    # n_right = 0 (mu_c in [D-1, D)) gives log(0) = -inf, an empty right half.
    log_right = -(1.0 - f) * inv_b + log1mexp(n_right * inv_b) - log_den
    return torch.logaddexp(log_left, log_right)


def active_slots(params: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Split params into (w, mu, b) in ``dtype``, with inactive slots set to (0, 0, 1); also
    return the activity mask (B, K, H, W)."""
    p = params.to(dtype)
    w, mu, b = p[:, :, 0], p[:, :, 1], p[:, :, 2]
    active = (w > 0) & torch.isfinite(w) & torch.isfinite(mu) & torch.isfinite(b)
    zero = torch.zeros((), dtype=dtype, device=p.device)
    one = torch.ones((), dtype=dtype, device=p.device)
    return (
        torch.where(active, w, zero),
        torch.where(active, mu, zero),
        torch.where(active, b, one),
        active,
    )


def mixture_coefficients(
    params: Tensor,
    num_bins: int,
    min_scale: float,
    dtype: torch.dtype,
    normalizer: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-slot rendering coefficients, each (B, K, H, W) in ``dtype``.

    Returns ``(mu_c, inv_b, log_c, total)`` such that the rendered mixture is
    ``sum_k exp(log_c_k - |d - mu_c_k| * inv_b_k)``, with ``log_c_k = log(w_k / N) - log Z_k``
    (``-inf`` for inactive slots) and ``N`` the pixel's ``normalizer`` (default: the total active
    weight ``total``, shape (B, H, W), so the mixture sums to 1 where ``total > 0``).
    """
    w, mu, b, active = active_slots(params, dtype)
    total = w.sum(1)
    norm = total if normalizer is None else normalizer.to(dtype)
    inv_b = 1.0 / b.clamp_min(min_scale)
    mu_c = mu.clamp(0.0, num_bins - 1.0)
    log_z = log_normalizer_inside(mu_c, inv_b, num_bins)
    tiny = torch.finfo(dtype).tiny
    log_w = torch.log(w.clamp_min(tiny)) - torch.log(norm.clamp_min(tiny)).unsqueeze(1)
    log_c = torch.where(active & (norm > 0).unsqueeze(1), log_w - log_z, float("-inf"))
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
