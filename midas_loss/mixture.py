"""Discrete mixtures of Laplacians over disparity bins: closed-form normaliser and rendering.

:func:`downsample_target` brings a target to a coarser bin axis and image grid (bins summed in
groups, pixels averaged in blocks), for networks supervised at a lower resolution.

A mode ``(w, mu, b)`` stands for the discrete Laplacian over bins ``d = 0..D-1``::

    p(d) = exp(-|d - mu| / b) / Z(mu, b),      Z(mu, b) = sum_{d=0}^{D-1} exp(-|d - mu| / b)

and a pixel's mixture is ``sum_k w_k p_k(d)`` normalised to sum 1 (divided by ``sum_k w_k``).
This equals the release's ``softmax(-|d - mu| / b, dim=D)`` per mode, weighted and normalised.

``Z`` has a closed form (two geometric series, split at ``floor(mu)``), evaluated here in log
space, so rendering never sums over ``d`` to normalise and never builds the whole
``(B, K, D, H, W)`` tensor: it works in row chunks, each a bounded (B, K, D, rows, W) block
(:func:`default_chunk_elements` elements by default) summed over K into the ``(B, D, H, W)`` output.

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

import torch
from torch import Tensor, nn

from .core.checks import (
    check_bool,
    check_floating,
    check_mask,
    check_number,
    check_params,
    shape_of,
)
from .core.dtypes import compute_dtype
from .kernels.render import (
    Workspace,
    active_slots,
    default_chunk_elements,
    exp_floor,
    for_chunks,
    log_normalizer_inside,
    mixture_coefficients,
    render_rows,
    render_rows_per_chunk,
)

__all__ = [
    "AT_MOST_ONE",
    "MIN_SCALE",
    "DownsampleTarget",
    "RenderMixture",
    "default_chunk_elements",
    "downsample_target",
    "exp_floor",
    "laplacian_log_normalizer",
    "mixture_weight",
    "render_mixture",
]

#: Floor applied to every Laplace scale ``b`` before use (the authors' release clamps at 1e-3).
MIN_SCALE: float = 1e-3

#: The normaliser's range with ``normalize=False``: a mixture is divided by ``max(sum w, 1)``.
AT_MOST_ONE: tuple[float, float] = (1.0, float("inf"))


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
    dtype = compute_dtype(like.dtype) if like is not None else torch.float32
    device = like.device if like is not None else None
    mu_t = mu if isinstance(mu, Tensor) else torch.tensor(float(mu), dtype=dtype, device=device)
    b_t = b if isinstance(b, Tensor) else torch.tensor(float(b), dtype=dtype, device=device)
    dtype = compute_dtype(mu_t.dtype, b_t.dtype)
    mu_t = mu_t.to(dtype)
    inv_b = 1.0 / b_t.to(dtype).clamp_min(min_scale)
    mu_c = mu_t.clamp(0.0, d - 1.0)
    outside = (mu_t - mu_c).abs()
    return log_normalizer_inside(mu_c, inv_b, d) - outside * inv_b


def mixture_weight(params: Tensor) -> Tensor:
    """Total weight ``sum_k w_k`` of the active slots (``w > 0``, all of w, mu, b finite).

    Shape: params (B, K, 3, H, W) -> (B, H, W), in float32 (float64 for float64 params)."""
    params = check_params("params", params)
    w, _, _, _ = active_slots(params, compute_dtype(params.dtype))
    return w.sum(1)


def render_mixture(
    params: Tensor,
    num_bins: int,
    *,
    min_scale: float = MIN_SCALE,
    chunk_elements: int | None = None,
    normalize: bool = True,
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
        normalize: Divide by ``sum_k w_k`` (True) or by ``max(sum_k w_k, 1)`` (False: weights
            that sum to at most 1 are used as given, as the ADL release's target,
            :class:`~midas_loss.ADLTarget`, whose weights sum to 0.8 where no other label
            clusters).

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
    check_bool("normalize", normalize)
    dtype = compute_dtype(params.dtype)
    with torch.no_grad():
        mu_c, inv_b, log_c, total = mixture_coefficients(
            params, d, min_scale, dtype, norm_range=None if normalize else AT_MOST_ONE
        )
        b_, k, _, h, w = params.shape
        out = torch.empty((b_, d, h, w), dtype=dtype, device=params.device)
        rows = render_rows_per_chunk(b_, k, d, w, h, chunk_elements)
        has_weight = (total > 0).unsqueeze(1)

        def work(ws: Workspace, r0: int, r1: int) -> None:
            scratch, _ = ws.buffers(r1 - r0)
            sl = slice(r0, r1)
            o = out[:, :, sl]
            render_rows(mu_c[:, :, sl], inv_b[:, :, sl], log_c[:, :, sl], o, scratch, ws.grid)
            o.mul_(has_weight[:, :, sl])  # exact zeros where there is no weight

        for_chunks(
            h,
            rows,
            params.device,
            lambda: Workspace(b_, k, d, min(rows, h), w, dtype, params.device),
            work,
        )
    return out


class RenderMixture(nn.Module):
    """Module form of :func:`render_mixture` (holds ``num_bins``, ``min_scale``, ``normalize``).

    Shape:
        - params: (B, K, 3, H, W)
        - output: (B, D, H, W), float32 (float64 for float64 params)
    """

    def __init__(self, num_bins: int, *, min_scale: float = MIN_SCALE, normalize: bool = True) -> None:
        super().__init__()
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        self.min_scale = float(check_number("min_scale", min_scale, minimum=0.0, strict_min=True))
        self.normalize = check_bool("normalize", normalize)

    def forward(self, params: Tensor) -> Tensor:
        return render_mixture(params, self.num_bins, min_scale=self.min_scale, normalize=self.normalize)

    def extra_repr(self) -> str:
        return f"num_bins={self.num_bins}, min_scale={self.min_scale}, normalize={self.normalize}"


def _dense_rows(target: Tensor, num_bins: int, r0: int, r1: int, min_scale: float) -> Tensor:
    """Rows ``r0:r1`` of the target as a dense (B, D, rows, W) distribution."""
    if target.dim() == 4:
        return target[:, :, r0:r1].to(compute_dtype(target.dtype))
    return render_mixture(target[..., r0:r1, :], num_bins, min_scale=min_scale)


def downsample_target(
    target: Tensor,
    num_bins: int | None = None,
    *,
    bin_group: int = 4,
    pool: int = 4,
    valid_mask: Tensor | None = None,
    min_scale: float = MIN_SCALE,
) -> Tensor:
    """A target distribution brought to a coarser disparity axis and image grid.

    Bins ``g*j .. g*j + g - 1`` are summed into bin ``j`` (``D -> D / g``, ``g = bin_group``), so
    coarse bin ``j`` holds the mass of the fine disparities ``[g*j, g*j + g)``; then each
    ``pool`` x ``pool`` block of pixels is averaged over its valid pixels (``H -> H / pool``,
    ``W -> W / pool``). A block with at least one valid pixel sums to 1 (to float rounding); a
    block without one is all zeros (no weight: the losses skip it). This is the target of a
    network's quarter-resolution distribution over ``D / 4`` bins (IGEV's initial disparity) with
    the defaults. The dense full-resolution target is rendered in bands of rows, never whole.

    Args:
        target: Mode parameters (channels w, mu, b) or a dense distribution over D bins.
        num_bins: D, the fine number of bins (needed for mode parameters; for a dense target
            None or its D).
        bin_group: ``g``, bins summed into one (D must be a multiple of it).
        pool: Block side in pixels (H and W must be multiples of it).
        valid_mask: Pixels that take part (None: those whose target has weight).
        min_scale: Floor of the Laplace scale when rendering mode parameters.

    Returns:
        The coarse distribution, float32 (float64 for a float64 target), on the target's device.

    Raises:
        ValueError: D, H or W not a multiple of ``bin_group`` / ``pool``, a missing or
            mismatched ``num_bins``, or a ``valid_mask`` of another size.

    Shape:
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - valid_mask: (B, H, W)
        - output: (B, D / bin_group, H / pool, W / pool)
    """
    target = check_floating("target", target)
    if target.dim() == 5:
        target = check_params("target", target)
        if num_bins is None:
            raise ValueError("num_bins: expected D (an integer >= 1) for mode parameters, got None")
    elif target.dim() != 4:
        raise ValueError(
            "target: expected mode parameters (B, K, 3, H, W) or a dense distribution "
            f"(B, D, H, W), got shape {shape_of(target)}"
        )
    elif num_bins is not None and num_bins != target.shape[1]:
        raise ValueError(
            f"num_bins: expected the dense target's D = {target.shape[1]} (or None), got {num_bins}"
        )
    d = int(check_number("num_bins", target.shape[1] if num_bins is None else num_bins, minimum=1, integer=True))
    g = int(check_number("bin_group", bin_group, minimum=1, integer=True))
    p = int(check_number("pool", pool, minimum=1, integer=True))
    check_number("min_scale", min_scale, minimum=0.0, strict_min=True)
    b_, h, w = target.shape[0], target.shape[-2], target.shape[-1]
    if d % g:
        raise ValueError(f"bin_group: expected a divisor of the number of bins D = {d}, got {g}")
    if h % p or w % p:
        raise ValueError(f"pool: expected a divisor of the image size H x W = {h} x {w}, got {p}")
    if valid_mask is not None:
        valid_mask = check_mask("valid_mask", valid_mask, b_, h, w)
        if valid_mask.device != target.device:
            raise ValueError(
                f"valid_mask: expected the target's device {target.device}, got {valid_mask.device}"
            )
    dtype = compute_dtype(target.dtype)
    out = torch.zeros((b_, d // g, h // p, w // p), dtype=dtype, device=target.device)
    row_elems = max(b_ * d * w * (1 if target.dim() == 4 else max(int(target.shape[1]), 1)), 1)
    band = max(p, default_chunk_elements(target.device) // row_elems // p * p)
    with torch.no_grad():
        for r0 in range(0, h, band):
            r1 = min(r0 + band, h)
            dense = _dense_rows(target.detach(), d, r0, r1, min_scale)  # (B, D, rows, W)
            if valid_mask is None:
                keep = dense.sum(1) > 0
            else:
                keep = valid_mask[:, r0:r1]
            dense = dense * keep.unsqueeze(1).to(dtype)
            rows = r1 - r0
            coarse = dense.reshape(b_, d // g, g, rows, w).sum(2)
            coarse = coarse.reshape(b_, d // g, rows // p, p, w // p, p).sum((3, 5))
            count = keep.to(dtype).reshape(b_, rows // p, p, w // p, p).sum((2, 4))
            out[:, :, r0 // p : r1 // p] = coarse / count.clamp_min(1.0).unsqueeze(1)
    return out


class DownsampleTarget(nn.Module):
    """Module form of :func:`downsample_target` (holds ``num_bins``, ``bin_group``, ``pool``).

    Shape:
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - valid_mask: (B, H, W), optional
        - output: (B, D / bin_group, H / pool, W / pool)
    """

    def __init__(
        self,
        num_bins: int,
        *,
        bin_group: int = 4,
        pool: int = 4,
        min_scale: float = MIN_SCALE,
    ) -> None:
        super().__init__()
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        self.bin_group = int(check_number("bin_group", bin_group, minimum=1, integer=True))
        self.pool = int(check_number("pool", pool, minimum=1, integer=True))
        self.min_scale = float(check_number("min_scale", min_scale, minimum=0.0, strict_min=True))
        if self.num_bins % self.bin_group:
            raise ValueError(
                f"bin_group: expected a divisor of num_bins = {self.num_bins}, got {self.bin_group}"
            )

    def forward(self, target: Tensor, valid_mask: Tensor | None = None) -> Tensor:
        return downsample_target(
            target,
            self.num_bins,
            bin_group=self.bin_group,
            pool=self.pool,
            valid_mask=valid_mask,
            min_scale=self.min_scale,
        )

    def extra_repr(self) -> str:
        return f"num_bins={self.num_bins}, bin_group={self.bin_group}, pool={self.pool}"
