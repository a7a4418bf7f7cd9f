"""The release's valid-pixel rule (``preset="official"``).

The release's ``train.py`` keeps the pixels with ``0 < disp <= D - 1`` (NaN compares false and
``+-inf`` fails one bound, so non-finite labels drop out). The paper preset's rule is
:func:`midas_loss.core.masks.valid_disparity`.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["official_valid_disparity"]


def official_valid_disparity(disp: Tensor, num_bins: int) -> Tensor:
    """Boolean mask of the labels the release's loss counts: ``0 < disp <= num_bins - 1``.

    Internal API of :mod:`midas_loss.official`.

    Args:
        disp: Disparity labels (NaN and inf give ``False``).
        num_bins: D, the number of bins.

    Shape:
        - disp: any
        - output: same as ``disp``
    """
    return (disp > 0) & (disp <= num_bins - 1)
