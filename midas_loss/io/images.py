"""Image and disparity readers: PNG/JPEG images, KITTI-style 16-bit PNG disparities, and a
dispatcher over the disparity formats the stereo datasets use.

Invalid disparities are returned as non-finite values, the package-wide convention
(``NaN`` by default for KITTI PNGs, whose 0 marks a pixel without ground truth). Pillow is
needed for PNG/JPEG (the ``cli`` or ``demo`` extra: ``pip install "midas-loss[cli]"``); it is
imported on first use, and the functions that need it raise an ImportError naming the extra.
"""

from __future__ import annotations

import os
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from ..core.checks import check_choice
from .pfm import read_pfm

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Normalize",
    "image_to_tensor",
    "read_disparity",
    "read_image",
    "read_kitti_disparity",
    "write_kitti_disparity",
]

Normalize = Literal["imagenet", "unit"]
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


def _pil() -> Any:
    try:
        from PIL import Image
    except ImportError as e:
        raise ImportError(
            'reading and writing PNG/JPEG files needs Pillow: pip install "midas-loss[cli]" '
            '(or "midas-loss[demo]", or pillow itself)'
        ) from e
    return Image


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a PNG/JPEG (any format Pillow reads) as 8-bit RGB.

    Grey or palette images are converted to RGB and an alpha channel is dropped, as the
    upstream stereo loaders do (``Image.convert("RGB")``).

    Needs Pillow: ``pip install "midas-loss[cli]"`` (or ``[demo]``).

    Args:
        path: The file.

    Returns:
        uint8 array.

    Raises:
        ImportError: Pillow is not installed (the message names the extra to install).

    Shape:
        - output: (H, W, 3)
    """
    image = _pil()
    with image.open(os.fspath(path)) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def image_to_tensor(image: np.ndarray, normalize: Normalize = "imagenet") -> Tensor:
    """Convert an 8-bit RGB image to a float32 network input.

    Args:
        image: uint8 RGB image.
        normalize: ``"imagenet"``: scale to [0, 1], then subtract the ImageNet mean and divide
            by its std (what PSMNet, GwcNet and PCWNet and the MIDAS release expect);
            ``"unit"``: scale to [0, 1] only.

    Returns:
        float32 tensor, channels first.

    Shape:
        - image: (H, W, 3)
        - output: (3, H, W)
    """
    check_choice("normalize", normalize, ("imagenet", "unit"))
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image: expected an RGB array of shape (H, W, 3), got {tuple(a.shape)}")
    if a.dtype != np.uint8:
        raise TypeError(f"image: expected dtype uint8, got {a.dtype}")
    t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float().div_(255.0)
    if normalize == "imagenet":
        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        t = t.sub_(mean).div_(std)
    return t.contiguous()


def read_kitti_disparity(
    path: str | os.PathLike[str], *, invalid: float = float("nan")
) -> np.ndarray:
    """Read a KITTI-style 16-bit PNG disparity map.

    The stored integer is ``round(256 * disparity)``; 0 marks a pixel without ground truth.

    Needs Pillow: ``pip install "midas-loss[cli]"`` (or ``[demo]``).

    Args:
        path: The file (a 16-bit greyscale PNG).
        invalid: Value given to the pixels stored as 0. Default ``NaN`` (non-finite, the
            package's mark of an invalid disparity); pass ``0.0`` for the upstream convention.

    Returns:
        float32 disparity in pixels.

    Raises:
        ImportError: Pillow is not installed (the message names the extra to install).
        ValueError: The PNG is not a single-channel 16-bit image (an 8-bit PNG would be
            silently misread by the /256 convention).

    Shape:
        - output: (H, W)
    """
    image = _pil()
    p = os.fspath(path)
    with image.open(p) as im:
        mode = im.mode
        if mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise ValueError(
                f"{p}: expected a 16-bit single-channel PNG (KITTI disparity), got mode {mode!r}"
            )
        raw = np.asarray(im)
    raw = raw.astype(np.int64)
    if raw.ndim != 2:
        raise ValueError(f"{p}: expected a single-channel PNG, got array shape {raw.shape}")
    if raw.min(initial=0) < 0 or raw.max(initial=0) > 65535:
        raise ValueError(
            f"{p}: expected 16-bit values in [0, 65535], got [{raw.min()}, {raw.max()}]"
        )
    disp = (raw.astype(np.float32) / np.float32(256.0)).astype(np.float32)
    disp[raw == 0] = np.float32(invalid)
    return disp


def write_kitti_disparity(path: str | os.PathLike[str], disp: np.ndarray) -> None:
    """Write a disparity map as a KITTI-style 16-bit PNG (``round(256 * d)``, 0 = invalid).

    Non-finite and non-positive disparities are written as 0 (invalid); values are clipped to
    the largest representable disparity, 65535 / 256 ≈ 256 px.

    Needs Pillow: ``pip install "midas-loss[cli]"`` (or ``[demo]``).

    Args:
        path: Destination file.
        disp: Disparity in pixels.

    Raises:
        ImportError: Pillow is not installed (the message names the extra to install).

    Shape:
        - disp: (H, W)
    """
    image = _pil()
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disp: expected shape (H, W), got {tuple(d.shape)}")
    valid = np.isfinite(d) & (d > 0)
    q = np.zeros(d.shape, dtype=np.uint16)
    q[valid] = np.clip(np.rint(d[valid] * 256.0), 1, 65535).astype(np.uint16)
    image.fromarray(q).save(os.fspath(path))


DispFormat = Literal["auto", "pfm", "png", "npy"]


def read_disparity(path: str | os.PathLike[str], *, fmt: DispFormat = "auto") -> np.ndarray:
    """Read a disparity map in any of the formats the stereo datasets use.

    Args:
        path: The file.
        fmt: ``"pfm"`` (SceneFlow, Middlebury; values as stored, so Middlebury's ``inf``
            stays the invalid mark), ``"png"`` (KITTI 16-bit, 0 -> ``NaN``), ``"npy"`` (a 2-D
            array), or ``"auto"`` to choose by the file extension. ``"png"`` needs Pillow
            (``pip install "midas-loss[cli]"`` or ``[demo]``).

    Returns:
        float32 disparity in pixels; invalid pixels are non-finite (PNG) or as stored.

    Raises:
        ImportError: A PNG and Pillow is not installed (the message names the extra).

    Shape:
        - output: (H, W)
    """
    check_choice("fmt", fmt, ("auto", "pfm", "png", "npy"))
    p = os.fspath(path)
    kind = fmt
    if kind == "auto":
        ext = os.path.splitext(p)[1].lower()
        kinds = {".pfm": "pfm", ".png": "png", ".npy": "npy"}
        if ext not in kinds:
            raise ValueError(
                f"{p}: cannot tell the disparity format from extension {ext!r} "
                "(expected .pfm, .png or .npy, or pass fmt=)"
            )
        kind = kinds[ext]
    if kind == "pfm":
        d = read_pfm(p)
        if d.ndim == 3:
            d = np.ascontiguousarray(d[..., 0])
    elif kind == "png":
        d = read_kitti_disparity(p)
    else:
        d = np.load(p, allow_pickle=False)
        if d.ndim != 2:
            raise ValueError(f"{p}: expected a 2-D disparity array, got shape {d.shape}")
        d = np.ascontiguousarray(d, dtype=np.float32)
    return d
