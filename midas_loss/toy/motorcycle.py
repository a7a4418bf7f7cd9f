"""The Middlebury 2014 "Motorcycle" pair that scikit-image ships, as a real test image.

``skimage.data.stereo_motorcycle()`` (bundled with scikit-image, no download) holds the
Middlebury 2014 Motorcycle training pair, down-sampled 4x by its authors: 500x741 RGB views
and the left disparity in pixels (range ~7-60), with ``+inf`` where there is no ground truth
(the scikit-image docstring says NaN; the data holds +inf). The convention is the package's:
``x_right = x_left - d``.

Half resolution (:func:`halve_stereo_pair`), the documented resampling rule:

* images: 2x2 box average (the same filter scikit-image used to make the 500x741 files); an
  odd last row or column is dropped first (741 -> 740 columns), so half-res pixel ``(i, j)``
  covers full-res pixels ``2i..2i+1``, ``2j..2j+1`` and sits at full-res position
  ``(2i + 0.5, 2j + 0.5)``;
* disparity: the package's block rule, :func:`midas_loss.datasets.halving.halve_disparity`:
  the mean of the block's four disparities, halved; a block is invalid (``+inf``) if any of
  its four pixels is invalid (not finite or not ``> 0``) or, when ``max_spread`` is given, if
  its four disparities differ by more than ``max_spread`` full-res pixels (a depth edge). With
  the default 1.0 this drops 1.2 % of the fully valid blocks of Motorcycle; 85 % of all blocks
  stay valid.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.checks import (
    check_choice,
    check_floating,
    check_number,
    check_rank,
    check_sample_sizes,
)
from ..datasets.halving import halve_disparity
from .textures import _skimage_data

__all__ = ["StereoPair", "halve_stereo_pair", "load_motorcycle"]


class StereoPair(NamedTuple):
    """A real stereo pair with ground truth.

    Attributes:
        left: Left image, float32 RGB in [0, 1].
        right: Right image, float32 RGB in [0, 1].
        disparity: Left disparity in pixels, float32; ``+inf`` where invalid.

    Shape:
        - left, right: (3, H, W)
        - disparity: (H, W)
    """

    left: Tensor
    right: Tensor
    disparity: Tensor


def halve_stereo_pair(
    left: Tensor, right: Tensor, disparity: Tensor, *, max_spread: float | None = 1.0
) -> StereoPair:
    """Half resolution of a stereo pair with the rule of the module docstring.

    Args:
        left: Left image.
        right: Right image.
        disparity: Left disparity in full-resolution pixels; invalid where not finite or not
            ``> 0``.
        max_spread: Largest spread (max - min, in full-resolution pixels) of a 2x2 block's
            disparities that still gives a valid half-res pixel; ``None`` keeps every block
            whose four pixels are valid.

    Returns:
        The half-resolution pair, disparity in half-resolution pixels, ``+inf`` where invalid.

    Shape:
        - left, right: (C, H, W) -> (C, H // 2, W // 2)
        - disparity: (H, W) -> (H // 2, W // 2)
    """
    check_rank("left", check_floating("left", left), 3, "(C, H, W)")
    check_rank("right", check_floating("right", right), 3, "(C, H, W)")
    check_rank("disparity", check_floating("disparity", disparity), 2, "(H, W)")
    check_sample_sizes(left, right, disparity)
    if max_spread is not None:
        check_number("max_spread", max_spread, minimum=0.0)
    h2, w2 = left.shape[1] // 2, left.shape[2] // 2
    if h2 == 0 or w2 == 0:
        raise ValueError(f"left: expected at least 2x2 pixels, got shape {tuple(left.shape)}")
    acc = torch.promote_types(left.dtype, torch.float32)
    lt = F.avg_pool2d(left[None, :, : 2 * h2, : 2 * w2].to(acc), 2)[0].to(left.dtype)
    rt = F.avg_pool2d(right[None, :, : 2 * h2, : 2 * w2].to(acc), 2)[0].to(right.dtype)
    half = halve_disparity(disparity, max_spread=max_spread)
    return StereoPair(lt.contiguous(), rt.contiguous(), half)


def load_motorcycle(
    resolution: Literal["full", "half", "quarter"] = "full", *, max_spread: float | None = 1.0
) -> StereoPair:
    """The Middlebury 2014 Motorcycle pair bundled with scikit-image.

    Args:
        resolution: ``"full"`` (500x741, as shipped), ``"half"`` (250x370, see
            :func:`halve_stereo_pair`) or ``"quarter"`` (125x185: halved twice, each time with
            ``max_spread``; small enough for fast tests).
        max_spread: Depth-edge rule of the halved disparity (ignored for ``"full"``).

    Returns:
        The pair; disparity ``+inf`` where invalid (no ground truth).

    Raises:
        ImportError: scikit-image is not installed (``pip install 'midas-loss[demo]'``).

    Shape:
        - left, right: (3, 500, 741), (3, 250, 370) or (3, 125, 185)
        - disparity: (500, 741), (250, 370) or (125, 185)
    """
    check_choice("resolution", resolution, ("full", "half", "quarter"))
    data = _skimage_data()
    left, right, disp = data.stereo_motorcycle()

    def to_tensor(img: np.ndarray) -> Tensor:
        return (
            torch.from_numpy(np.ascontiguousarray(img))
            .permute(2, 0, 1)
            .float()
            .div_(255.0)
            .contiguous()
        )

    d = np.asarray(disp, dtype=np.float32).copy()
    d[~np.isfinite(d)] = np.inf  # one invalid marker, whatever the scikit-image version uses
    pair = StereoPair(to_tensor(left), to_tensor(right), torch.from_numpy(d))
    if resolution in ("half", "quarter"):
        pair = halve_stereo_pair(*pair, max_spread=max_spread)
    if resolution == "quarter":
        pair = halve_stereo_pair(*pair, max_spread=max_spread)
    return pair
