"""The release's loss target (``preset="official"`` of :func:`midas_loss.mixture_laplacian_ce`).

The release (xxxupeng/MIDAS at 98b5a0f, ``train.py``) corrects the label slot
(:func:`~midas_loss.official.correction.official_label_correction`), divides the rendered
mixture by its total weight clamped to :data:`NORM_RANGE`, and keeps the pixels with
``0 < disp <= D - 1`` whose target sums to 1 (``torch.isclose(sum, 1, atol=1e-3)``). Here the
sum comes from the closed form (equal to the dense sum up to float rounding). A dense target is
used as given (no correction) under the same rule.
"""

from __future__ import annotations

import struct

import torch
from torch import Tensor

from ..kernels.render import mixture_coefficients
from .correction import official_label_correction
from .masks import official_valid_disparity

__all__ = ["NORM_RANGE", "OFFICIAL_SUM_ATOL", "official_loss_target", "official_sum_ok"]

#: Tolerance of the official preset's "target sums to 1" test (``torch.isclose(.., atol=1e-3)``).
OFFICIAL_SUM_ATOL: float = 1e-3
_SUM_RTOL = 1e-5  # torch.isclose's default, which the release uses
#: The release divides the mixture by its sum clamped to this range before its test.
NORM_RANGE: tuple[float, float] = (1e-3, 1e3)


def _allowed_error(dtype: torch.dtype) -> float:
    """``atol + rtol * |1|`` rounded as ``torch.isclose`` computes it in ``dtype`` (float32 or
    float64), as a Python number that converts to that dtype exactly."""
    if dtype == torch.float64:
        return OFFICIAL_SUM_ATOL + _SUM_RTOL

    def f32(x: float) -> float:
        return struct.unpack("f", struct.pack("f", x))[0]

    return f32(f32(OFFICIAL_SUM_ATOL) + f32(_SUM_RTOL))


def official_sum_ok(total: Tensor) -> Tensor:
    """The release's ``isclose(target.sum(D), 1, atol=1e-3)`` for a mixture of total weight
    ``total``, which the release divides by ``total.clamp(1e-3, 1e3)``. Internal API.

    ``torch.isclose`` against 1 is ``|s - 1| <= atol + rtol`` (false for NaN and infinities),
    written out here in three operations instead of its ten.

    Shape:
        - total: any, float32 or float64
        - output: same as ``total``
    """
    s = total / total.clamp(*NORM_RANGE)
    return (s - 1.0).abs_() <= _allowed_error(s.dtype)


def official_loss_target(
    target: Tensor, disp: Tensor, num_bins: int, min_scale: float, dtype: torch.dtype
) -> tuple[tuple[Tensor, Tensor, Tensor] | None, Tensor]:
    """Rendering coefficients and valid pixels of the release's loss target. Internal API.

    Args:
        target: Mode parameters (corrected here) or a dense target (used as given); constant.
        disp: Ground-truth disparity.
        num_bins: D.
        min_scale: Floor of the Laplace scales.
        dtype: Compute dtype.

    Returns:
        ``((mu_c, inv_b, log_c), valid)`` for mode parameters (see
        :func:`midas_loss.kernels.render.mixture_coefficients`), ``(None, valid)`` for a dense target.

    Shape:
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - disp: (B, H, W)
        - coefficients: (B, K, H, W) each; valid: (B, H, W)
    """
    if target.dim() == 5:
        params = official_label_correction(target.to(dtype), disp)
        mu_c, inv_b, log_c, total = mixture_coefficients(
            params, num_bins, min_scale, dtype, norm_range=NORM_RANGE
        )
        coeffs: tuple[Tensor, Tensor, Tensor] | None = (mu_c, inv_b, log_c)
        has_target = official_sum_ok(total)
    else:
        coeffs = None
        has_target = official_sum_ok(target.to(dtype).sum(1))
    return coeffs, has_target & official_valid_disparity(disp.to(dtype), num_bins)
