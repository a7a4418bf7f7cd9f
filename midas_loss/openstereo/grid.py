"""A coordinate grid that the data transforms crop like the images, and the window it then
stands for (internal API).

OpenStereo's crops cut every (H, W, ...) array of a sample (the right image with its own row
offset when the crop jitters in y). A grid of each pixel's coordinates run through the same
crop therefore says where the crop was taken: the cache path reads the target of that window
(:mod:`midas_loss.openstereo.data`), online targets cut the members' window around it
(:mod:`midas_loss.openstereo.online`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["GRID_KEY", "coordinate_grid", "grid_window"]

#: Key of the coordinate grid while the transforms run (removed before the sample is returned).
GRID_KEY = "midas_grid"


def coordinate_grid(height: int, width: int) -> np.ndarray:
    """Each pixel's (row, column), int32.

    Shape:
        - output: (height, width, 2)
    """
    rows = np.broadcast_to(np.arange(height, dtype=np.int32)[:, None], (height, width))
    cols = np.broadcast_to(np.arange(width, dtype=np.int32)[None, :], (height, width))
    return np.stack((rows, cols), axis=-1)


def grid_window(grid: Any, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The window ``(top, left, height, width)`` a transformed coordinate grid stands for.

    Raises:
        RuntimeError: The grid is not an unmoved window of ``size`` (a transform moved the
            images or the disparity without it).

    Shape:
        - grid: (h, w, 2), rows then columns
    """
    g = grid if isinstance(grid, Tensor) else torch.from_numpy(np.ascontiguousarray(grid))
    g = g.to(torch.int64)
    h, w = size
    if g.dim() != 3 or tuple(g.shape) != (h, w, 2):
        raise RuntimeError(
            f"{GRID_KEY}: expected the disparity's window ({h}, {w}, 2) after the transforms, "
            f"got {tuple(g.shape)}; a transform moved pixels without the target"
        )
    top, left = int(g[0, 0, 0]), int(g[0, 0, 1])
    want_r = torch.arange(top, top + h).view(h, 1).expand(h, w)
    want_c = torch.arange(left, left + w).view(1, w).expand(h, w)
    if not (torch.equal(g[..., 0], want_r) and torch.equal(g[..., 1], want_c)):
        raise RuntimeError(
            f"{GRID_KEY}: expected a plain window at ({top}, {left}) after the transforms, got "
            "moved coordinates; a transform flipped, scaled or padded pixels without the target"
        )
    return top, left, h, w
