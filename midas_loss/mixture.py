"""Discrete mixtures of Laplacians over disparity bins: closed-form normaliser and rendering.

A mode ``(w, mu, b)`` stands for the discrete Laplacian over bins ``d = 0..D-1``::

    p(d) = exp(-|d - mu| / b) / Z(mu, b),      Z(mu, b) = sum_{d=0}^{D-1} exp(-|d - mu| / b)

and a pixel's mixture is ``sum_k w_k p_k(d)`` normalised to sum 1 (divided by ``sum_k w_k``).
This equals the release's ``softmax(-|d - mu| / b, dim=D)`` per mode, weighted and normalised.

``Z`` has a closed form (two geometric series, split at ``floor(mu)``), evaluated here in log
space, so rendering never sums over ``d`` to normalise and never builds the whole
``(B, K, D, H, W)`` tensor: it works in row chunks, each a bounded (B, K, D, rows, W) block
(:data:`CPU_CHUNK_ELEMENTS` elements by default) summed over K into the ``(B, D, H, W)`` output.

Numerics:

* The Laplace scale is floored at :data:`MIN_SCALE` (``1e-3``, the release's
  ``b.clamp(min=1e-3)``), so a spike (``b = 0``) renders as a delta on the bin nearest ``mu``
  (split between two bins only when ``mu`` is half-way). All arithmetic is done in log space in
  float32 (float64 for float64 input), which stays accurate for that floor: nothing overflows
  (``log Z`` is at most ``log D``), and each mode's log-density is clamped at
  :func:`exp_floor` (-80 in float32) before ``exp``, so far tails are ~1e-35 instead of
  subnormal or 0 (exact zeros are kept on pixels without weight). Very large scales are fine
  too (``Z -> D``).
* A location outside ``[0, D-1]`` is allowed. Since every bin then lies on the same side of
  ``mu``, ``exp(-|d - mu| / b) = exp(-o / b) exp(-|d - mu_c| / b)`` with ``mu_c`` the nearest
  bin edge and ``o = |mu - mu_c|``; the factor cancels in ``p(d)``, so a mode outside the range
  renders exactly like one at the boundary, and ``log Z = -o / b + log Z(mu_c, b)``.
* A slot takes part when its ``w > 0`` and ``w``, ``mu`` and ``b`` are all finite; any other slot
  (the empty ``(0, 0, 1)`` placeholder, negative or NaN weights) is ignored, without touching its
  NaN values. A pixel with no such slot renders all zeros.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch import Tensor, nn

from .core.checks import check_number, check_params

__all__ = [
    "CPU_CHUNK_ELEMENTS",
    "DEVICE_CHUNK_ELEMENTS",
    "MIN_SCALE",
    "RenderMixture",
    "default_chunk_elements",
    "exp_floor",
    "laplacian_log_normalizer",
    "mixture_weight",
    "render_mixture",
]

#: Floor applied to every Laplace scale ``b`` before use (the authors' release clamps at 1e-3).
MIN_SCALE: float = 1e-3

#: Default size, in elements, of one (B, K, D, rows, W) work chunk on CPU: 2**21 (8 MiB of
#: float32, per worker thread). All K modes of a row chunk are evaluated by one broadcast
#: operation each, then summed over K, so the number of operations per chunk does not grow
#: with K (the full (B, K, D, H, W) tensor is never built, only this block of it). Measured at
#: B=4, K=5, D=192, 128x256, forward + backward on 2 cores: 2**19..2**23 within 10 % of each
#: other single-threaded; 2**21 is the smallest with the best 2-thread time.
CPU_CHUNK_ELEMENTS: int = 1 << 21
#: Default chunk size on accelerators (fewer, larger kernels): 2**25 elements (128 MiB float32).
DEVICE_CHUNK_ELEMENTS: int = 1 << 25


def _compute_dtype(*tensors: Tensor) -> torch.dtype:
    """float64 if any input is float64, else float32 (half inputs are computed in float32)."""
    if any(t.dtype == torch.float64 for t in tensors):
        return torch.float64
    return torch.float32


def _log1mexp(x: Tensor) -> Tensor:
    """``log(1 - exp(-x))`` for ``x >= 0`` (``-inf`` at 0: an empty geometric series).

    ``log(-expm1(-x))`` is accurate to the last bit for small ``x``; for large ``x`` its
    absolute error is below the dtype's epsilon, which is all the sums it enters (in log space)
    need. ``x`` is capped at 50 (the value is then ``-exp(-x) > -2e-22``, i.e. 0 to that
    precision) to keep ``expm1`` off its slow path for huge arguments; ``torch.log1p`` is not
    used because it is not vectorised on CPU (10x slower here)."""
    return torch.log(-torch.expm1(-x.clamp_max(50.0)))


def _log_normalizer_inside(mu_c: Tensor, inv_b: Tensor, num_bins: int) -> Tensor:
    """``log Z`` for ``mu_c`` in ``[0, D-1]``, from two geometric series split at ``floor(mu_c)``.

    Bins ``0..m`` (``m = floor(mu_c)``, ``m + 1`` of them) lie at distances ``f, f+1, ..`` left of
    ``mu_c`` (``f = mu_c - m``), bins ``m+1..D-1`` (``D-1-m``) at ``1-f, 2-f, ..`` right of it::

        Z = e^{-f/b} (1 - r^{m+1}) / (1 - r) + e^{-(1-f)/b} (1 - r^{D-1-m}) / (1 - r),  r = e^{-1/b}
    """
    m = torch.floor(mu_c)
    f = mu_c - m
    n_left = m + 1.0
    n_right = (num_bins - 1.0) - m
    log_den = _log1mexp(inv_b)
    log_left = -f * inv_b + _log1mexp(n_left * inv_b) - log_den
    # n_right = 0 (mu_c in [D-1, D)) gives log(0) = -inf, an empty right half.
    log_right = -(1.0 - f) * inv_b + _log1mexp(n_right * inv_b) - log_den
    return torch.logaddexp(log_left, log_right)


def laplacian_log_normalizer(
    mu: Tensor | float, b: Tensor | float, num_bins: int, *, min_scale: float = MIN_SCALE
) -> Tensor:
    """Log of the discrete Laplacian's normaliser ``Z = sum_{d=0}^{D-1} exp(-|d - mu| / b)``.

    Closed form (two geometric series split at ``floor(mu)``) in log space; ``mu`` may be
    fractional and may lie outside ``[0, D-1]`` (then ``log Z = -o / b + log Z(mu_c)`` with
    ``mu_c`` the nearest of 0 and D-1 and ``o = |mu - mu_c|``). ``b`` is floored at ``min_scale``.

    Args:
        mu: Locations in bins (finite).
        b: Laplace scales (finite, any sign; floored at ``min_scale``).
        num_bins: ``D >= 1``.
        min_scale: Floor of ``b`` (> 0), :data:`MIN_SCALE` by default.

    Returns:
        ``log Z`` in float32 (float64 if an input is float64), shape ``broadcast(mu, b)``. A
        Python number takes the dtype of the other argument (float32 if both are numbers).
    """
    d = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    check_number("min_scale", min_scale, minimum=0.0, strict_min=True)
    for name, t in (("mu", mu), ("b", b)):
        if isinstance(t, Tensor) and not t.is_floating_point():
            raise TypeError(
                f"{name}: expected a floating-point tensor or number, got dtype {t.dtype}"
            )
    like = mu if isinstance(mu, Tensor) else b if isinstance(b, Tensor) else None
    dtype = _compute_dtype(like) if like is not None else torch.float32
    device = like.device if like is not None else None
    mu_t = mu if isinstance(mu, Tensor) else torch.tensor(float(mu), dtype=dtype, device=device)
    b_t = b if isinstance(b, Tensor) else torch.tensor(float(b), dtype=dtype, device=device)
    dtype = _compute_dtype(mu_t, b_t)
    mu_t = mu_t.to(dtype)
    inv_b = 1.0 / b_t.to(dtype).clamp_min(min_scale)
    mu_c = mu_t.clamp(0.0, d - 1.0)
    outside = (mu_t - mu_c).abs()
    return _log_normalizer_inside(mu_c, inv_b, d) - outside * inv_b


def _active_slots(params: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor, Tensor]:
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


def mixture_weight(params: Tensor) -> Tensor:
    """Total weight ``sum_k w_k`` of the active slots (``w > 0``, all of w, mu, b finite).

    Shape: params (B, K, 3, H, W) -> (B, H, W), in float32 (float64 for float64 params)."""
    params = check_params("params", params)
    w, _, _, _ = _active_slots(params, _compute_dtype(params))
    return w.sum(1)


def _mixture_coefficients(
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
    w, mu, b, active = _active_slots(params, dtype)
    total = w.sum(1)
    norm = total if normalizer is None else normalizer.to(dtype)
    inv_b = 1.0 / b.clamp_min(min_scale)
    mu_c = mu.clamp(0.0, num_bins - 1.0)
    log_z = _log_normalizer_inside(mu_c, inv_b, num_bins)
    tiny = torch.finfo(dtype).tiny
    log_w = torch.log(w.clamp_min(tiny)) - torch.log(norm.clamp_min(tiny)).unsqueeze(1)
    log_c = torch.where(active & (norm > 0).unsqueeze(1), log_w - log_z, float("-inf"))
    return mu_c, inv_b, log_c, total


def exp_floor(dtype: torch.dtype) -> float:
    """Smallest exponent passed to ``exp`` when rendering: -80 in float32, -700 in float64.

    ``exp`` of arguments below the normal range (about -87 in float32) takes a slow path on
    CPUs (10-20x slower) and yields subnormals that slow down every later operation, so each
    mode's log-density is clamped here first. Bins whose exact value is below
    ``exp(-80) ~ 1.8e-35`` (float32) therefore get that value instead; this is far below the
    float32 resolution of any probability that matters (the total added mass is at most
    ``K * D * 1.8e-35``). :func:`render_mixture` still returns exact zeros on pixels without
    weight."""
    return -700.0 if dtype == torch.float64 else -80.0


class _Workspace:
    """Reusable buffers for row-chunk rendering: a (B, K, D, rows, W) scratch and a
    (B, D, rows, W) target, both contiguous prefixes of flat allocations made once."""

    def __init__(
        self, batch: int, k_modes: int, num_bins: int, rows: int, width: int, dtype, device
    ):
        self.shape = (batch, k_modes, num_bins, rows, width)
        self._scratch = torch.empty(
            batch * k_modes * num_bins * rows * width, dtype=dtype, device=device
        )
        self._target = torch.empty(batch * num_bins * rows * width, dtype=dtype, device=device)
        self.grid = torch.arange(num_bins, dtype=dtype, device=device).view(1, 1, num_bins, 1, 1)

    def buffers(self, rows: int) -> tuple[Tensor, Tensor]:
        b_, k, d, _, w = self.shape
        scratch = self._scratch[: b_ * k * d * rows * w].view(b_, k, d, rows, w)
        target = self._target[: b_ * d * rows * w].view(b_, d, rows, w)
        return scratch, target


def _render_rows(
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
    pixels without weight if it needs exact zeros there. ``grid`` is ``arange(D)`` as
    (1, 1, D, 1, 1)."""
    if mu_c.shape[1] == 0:
        return out.zero_()
    mu_c, inv_b, log_c = mu_c.unsqueeze(2), inv_b.unsqueeze(2), log_c.unsqueeze(2)
    torch.sub(grid, mu_c, out=scratch)
    scratch.abs_()
    torch.addcmul(log_c, scratch, inv_b, value=-1.0, out=scratch)
    scratch.clamp_min_(exp_floor(scratch.dtype)).exp_()
    return torch.sum(scratch, dim=1, out=out)


def default_chunk_elements(device: torch.device) -> int:
    """:data:`CPU_CHUNK_ELEMENTS` on CPU, :data:`DEVICE_CHUNK_ELEMENTS` elsewhere."""
    return CPU_CHUNK_ELEMENTS if device.type == "cpu" else DEVICE_CHUNK_ELEMENTS


def _rows_per_chunk(
    batch: int, k_modes: int, num_bins: int, width: int, height: int, chunk_elements: int
) -> int:
    """Rows per chunk so that a (B, K, D, rows, W) chunk has at most ``chunk_elements``
    elements (at least one row)."""
    per_row = max(1, batch * max(k_modes, 1) * num_bins * width)
    return max(1, min(max(height, 1), chunk_elements // per_row))


@functools.cache
def _openmp() -> bool:
    """ATen runs on OpenMP, whose thread-count setting is per thread (see :func:`_for_chunks`)."""
    return "parallel backend: OpenMP" in torch.__config__.parallel_info()


def _for_chunks(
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
    per chunk): on a 2-core machine shared with other work, each barrier cost a scheduling
    delay and made the loss about 10x slower. Each worker sets its own thread count to 1
    (OpenMP's setting is per thread) and restores the process-wide default when it ends; the
    calling thread's setting is not touched. Only with ATen's OpenMP backend (the usual build);
    other backends run in order. ``work`` must write disjoint outputs per chunk."""
    ranges = [(r0, min(height, r0 + rows)) for r0 in range(0, height, rows)]
    nthreads = torch.get_num_threads()
    workers = min(nthreads, len(ranges)) if device.type == "cpu" and _openmp() else 1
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


def render_mixture(
    params: Tensor,
    num_bins: int,
    *,
    min_scale: float = MIN_SCALE,
    chunk_elements: int | None = None,
) -> Tensor:
    """Render mode parameters into a dense distribution over ``D = num_bins`` bins.

    ``target[d] = sum_k w_k exp(-|d - mu_k| / b_k) / Z_k / sum_k w_k`` over the active slots
    (``w > 0``, all of w, mu, b finite), with the closed-form normaliser ``Z_k``
    (:func:`laplacian_log_normalizer`) and ``b`` floored at ``min_scale``. Pixels with weight sum
    to 1 (to float rounding); pixels without any active slot are all zeros. No
    ``(B, K, D, H, W)`` tensor is built: the work goes in row chunks of at most
    ``chunk_elements`` (B, K, D, rows, W) elements. Not differentiable with respect to
    ``params`` (a target).

    Args:
        params: Mode parameters, channels (w, mu, b); any floating dtype.
        num_bins: ``D >= 1`` (taken from the prediction by the losses; never assumed 192).
        min_scale: Floor of the Laplace scale (> 0), :data:`MIN_SCALE` by default.
        chunk_elements: Size in elements of one (B, K, D, rows, W) work chunk (speed and
            memory only; at least one row is processed at a time); None picks
            :func:`default_chunk_elements` for the device.

    Returns:
        The distribution in float32 for half and float32 params, float64 for float64 params.

    Shape:
        - params: (B, K, 3, H, W)
        - output: (B, D, H, W)
    """
    params = check_params("params", params)
    d = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    check_number("min_scale", min_scale, minimum=0.0, strict_min=True)
    if chunk_elements is None:
        chunk_elements = default_chunk_elements(params.device)
    check_number("chunk_elements", chunk_elements, minimum=1, integer=True)
    dtype = _compute_dtype(params)
    with torch.no_grad():
        mu_c, inv_b, log_c, total = _mixture_coefficients(params, d, min_scale, dtype)
        b_, k, _, h, w = params.shape
        out = torch.empty((b_, d, h, w), dtype=dtype, device=params.device)
        rows = _rows_per_chunk(b_, k, d, w, h, chunk_elements)
        has_weight = (total > 0).unsqueeze(1)

        def work(ws: _Workspace, r0: int, r1: int) -> None:
            scratch, _ = ws.buffers(r1 - r0)
            sl = slice(r0, r1)
            o = out[:, :, sl]
            _render_rows(mu_c[:, :, sl], inv_b[:, :, sl], log_c[:, :, sl], o, scratch, ws.grid)
            o.mul_(has_weight[:, :, sl])  # exact zeros where there is no weight

        _for_chunks(
            h,
            rows,
            params.device,
            lambda: _Workspace(b_, k, d, min(rows, h), w, dtype, params.device),
            work,
        )
    return out


class RenderMixture(nn.Module):
    """Module form of :func:`render_mixture` (holds ``num_bins`` and ``min_scale``).

    Shape:
        - params: (B, K, 3, H, W)
        - output: (B, D, H, W), float32 (float64 for float64 params)
    """

    def __init__(self, num_bins: int, *, min_scale: float = MIN_SCALE) -> None:
        super().__init__()
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        self.min_scale = float(check_number("min_scale", min_scale, minimum=0.0, strict_min=True))

    def forward(self, params: Tensor) -> Tensor:
        return render_mixture(params, self.num_bins, min_scale=self.min_scale)

    def extra_repr(self) -> str:
        return f"num_bins={self.num_bins}, min_scale={self.min_scale}"
