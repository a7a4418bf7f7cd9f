"""Half resolution from full-resolution data: the one 2x2-block rule of the package.

Half-resolution pixel ``(i, j)`` is made from the full-resolution block ``2i..2i+1`` x
``2j..2j+1`` (an odd trailing row or column is dropped first), so it sits at full-resolution
position ``(2i + 0.5, 2j + 0.5)``.

* disparity (:func:`halve_disparity`): the mean of the block's four disparities, halved, which
  is exact for a plane at that position (``x'_r = (x_l - d - 0.5) / 2 = x'_l - d / 2``). A block
  is invalid if any of its four labels is invalid (not finite or not ``> 0``, the rule of
  :func:`~midas_loss.core.masks.valid_disparity`) or, when ``max_spread`` is given, if its four
  disparities differ by more than ``max_spread`` full-resolution pixels (a depth edge, where
  the mean would be a disparity that exists on neither side). **Invalid marker: ``+inf``**;
  every consumer tests ``isfinite`` (the metrics treat non-finite labels as invalid).
* 8-bit images (:func:`halve_block_mean`): the block mean of each channel, rounded half up.

Used by the Middlebury reader (``half_from_full=True``, no spread rule) and by the Motorcycle
pair of the toy package (:func:`~midas_loss.toy.halve_stereo_pair`, spread rule 1 px).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..core.checks import check_floating, check_number, check_rank
from ..core.masks import valid_disparity

__all__ = ["halve_block_mean", "halve_disparity"]


def halve_block_mean(image: np.ndarray) -> np.ndarray:
    """Halve an 8-bit image by 2x2 block means, rounded half up (odd trailing row/col dropped).

    Shape:
        - image: (H, W, C) or (H, W)
        - output: (H // 2, W // 2, C) or (H // 2, W // 2)
    """
    h, w = image.shape[0] // 2 * 2, image.shape[1] // 2 * 2
    a = image[:h, :w].astype(np.int32)
    s = a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]
    return ((s + 2) // 4).astype(np.uint8)


def halve_disparity(
    disparity: Tensor,
    *,
    max_spread: float | None = None,
    accumulate: torch.dtype | None = None,
) -> Tensor:
    """Half-resolution disparity by the block rule of the module docstring.

    Args:
        disparity: Left disparity in full-resolution pixels; invalid where not finite or
            not ``> 0``.
        max_spread: Largest spread (max - min, in full-resolution pixels) of a block's four
            disparities that still gives a valid half-resolution pixel; ``None``: no limit.
        accumulate: Floating dtype of the block mean (default: ``disparity``'s dtype, at least
            float32). The result is rounded to ``disparity``'s dtype either way.

    Returns:
        Disparity in half-resolution pixels, in ``disparity``'s dtype; ``+inf`` where invalid.

    Raises:
        ValueError: ``disparity`` is smaller than 2x2 or ``max_spread`` is negative.

    Shape:
        - disparity: (H, W)
        - output: (H // 2, W // 2)
    """
    check_rank("disparity", check_floating("disparity", disparity), 2, "(H, W)")
    if max_spread is not None:
        check_number("max_spread", max_spread, minimum=0.0)
    if accumulate is not None and not accumulate.is_floating_point:
        raise TypeError(f"accumulate: expected a floating dtype, got {accumulate}")
    h2, w2 = disparity.shape[0] // 2, disparity.shape[1] // 2
    if h2 == 0 or w2 == 0:
        raise ValueError(
            f"disparity: expected at least 2x2 pixels, got shape {tuple(disparity.shape)}"
        )
    acc = accumulate or torch.promote_types(disparity.dtype, torch.float32)
    blocks = (
        disparity[: 2 * h2, : 2 * w2]
        .to(acc)
        .reshape(h2, 2, w2, 2)
        .permute(0, 2, 1, 3)
        .reshape(h2, w2, 4)
    )
    valid = valid_disparity(blocks).all(dim=-1)
    safe = torch.where(valid[..., None], blocks, torch.zeros_like(blocks))
    if max_spread is not None:
        spread = safe.amax(dim=-1) - safe.amin(dim=-1)
        valid &= spread <= max_spread
    half = torch.where(valid, safe.mean(dim=-1) / 2, torch.full_like(safe[..., 0], float("inf")))
    return half.to(disparity.dtype).contiguous()
