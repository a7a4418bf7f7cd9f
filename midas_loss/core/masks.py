"""Which ground-truth pixels count: the paper preset's valid-pixel rule.

A disparity label is *valid* when it is finite, ``> 0`` and ``< num_bins`` (a network with D
bins cannot represent ``d >= D``; 0 and non-finite values mark missing ground truth in
SceneFlow, KITTI, Middlebury and ETH3D alike). The loss, the metrics and the toy pipeline use
this rule. The official preset's rule lives in :mod:`midas_loss.official.masks`.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["valid_disparity"]


def valid_disparity(
    disp: Tensor, num_bins: float | None = None, *, allow_zero: bool = False
) -> Tensor:
    """Boolean mask of the labels that count.

    Args:
        disp: Disparity labels.
        num_bins: Exclusive upper bound (D, or a metric's ``max_disp``); ``None``: no bound.
        allow_zero: Also accept ``disp == 0``. Target construction does (a label at bin 0
            still gets its target, so that a cache stays usable if a user's loss counts
            ``d = 0``); the loss and the metrics do not (0 means "no ground truth").

    Shape:
        - disp: any
        - output: same as ``disp``
    """
    low = (disp >= 0) if allow_zero else (disp > 0)  # false for NaN and -inf
    if num_bins is None:
        return low & disp.isfinite()
    return low & (disp < num_bins)  # false for NaN and +inf: finite without isfinite's 4 ops
