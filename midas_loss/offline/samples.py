"""Reading the samples of a generation run (internal API of :mod:`midas_loss.offline`)."""

from __future__ import annotations

from typing import Any

import torch

from ..core.checks import check_sample_sizes
from ..io.filelist import StereoSample
from ..io.images import Normalize, image_to_tensor, read_disparity, read_image

__all__ = ["LabelReader", "PairReader", "disparity_size", "image_size"]


class PairReader(torch.utils.data.Dataset):
    """The normalised pairs and disparities of file-list samples, for a ``DataLoader``.

    Item ``i`` is ``(i, left, right, disparity, None)``, or ``(i, None, None, None, error)``
    when sample ``i`` cannot be read (reported per sample; the run goes on).

    Shape:
        - left, right: (3, H, W)
        - disparity: (H, W)
    """

    def __init__(self, samples: list[StereoSample], normalize: Normalize) -> None:
        self.samples = samples
        self.normalize = normalize

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> tuple[Any, ...]:
        s = self.samples[i]
        try:
            left = image_to_tensor(read_image(s.resolve("left")), self.normalize)
            right = image_to_tensor(read_image(s.resolve("right")), self.normalize)
            disp = torch.from_numpy(read_disparity(s.resolve("disparity")))
            check_sample_sizes(left, right, disp)
            return i, left, right, disp, None
        except Exception as e:  # reported per sample, the run goes on
            return i, None, None, None, f"{type(e).__name__}: {e}"


class LabelReader(torch.utils.data.Dataset):
    """The disparities alone of file-list samples, for a ``DataLoader`` (targets built from
    the label, such as ADL's, read no image).

    Item ``i`` is ``(i, disparity, None)``, or ``(i, None, error)`` when sample ``i``'s
    disparity cannot be read (reported per sample; the run goes on).

    Shape:
        - disparity: (H, W)
    """

    def __init__(self, samples: list[StereoSample]) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> tuple[Any, ...]:
        try:
            return i, torch.from_numpy(read_disparity(self.samples[i].resolve("disparity"))), None
        except Exception as e:  # reported per sample, the run goes on
            return i, None, f"{type(e).__name__}: {e}"


def image_size(path: str) -> tuple[int, int] | None:
    """``(H, W)`` of an image from its header (``None`` if it cannot be read)."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size[1], im.size[0]
    except Exception:
        return None


def disparity_size(path: str) -> tuple[int, int] | None:
    """``(H, W)`` of a disparity map, read whole (``None`` if it cannot be read)."""
    try:
        h, w = read_disparity(path).shape
    except Exception:
        return None
    return int(h), int(w)
