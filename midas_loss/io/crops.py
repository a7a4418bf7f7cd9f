"""Crops and rescaling that keep images, disparity and cached targets aligned."""

from __future__ import annotations

from typing import TypeVar

import torch
from torch import Tensor

from ..core.checks import check_floating, check_number, check_tensor

__all__ = ["paired_random_crop", "random_crop_offset", "scale_target"]

T = TypeVar("T", Tensor, None)


def _size(size: tuple[int, int] | list[int]) -> tuple[int, int]:
    if not isinstance(size, (tuple, list)) or len(size) != 2:
        raise ValueError(f"size: expected (height, width), got {size!r}")
    h = int(check_number("size[0]", size[0], minimum=1, integer=True))
    w = int(check_number("size[1]", size[1], minimum=1, integer=True))
    return h, w


def random_crop_offset(
    height: int,
    width: int,
    size: tuple[int, int],
    generator: torch.Generator | None = None,
) -> tuple[int, int]:
    """A uniformly random top-left corner of a ``size`` window inside a ``height``×``width`` image.

    Args:
        height: Image rows.
        width: Image columns.
        size: Window (rows, columns); must fit in the image.
        generator: Source of randomness (``None``: torch's global generator).

    Returns:
        ``(top, left)``.
    """
    ch, cw = _size(size)
    check_number("height", height, minimum=1, integer=True)
    check_number("width", width, minimum=1, integer=True)
    if ch > height or cw > width:
        raise ValueError(
            f"size: expected a crop no larger than the image {height}x{width}, got {ch}x{cw}"
        )
    top = int(torch.randint(0, height - ch + 1, (1,), generator=generator))
    left = int(torch.randint(0, width - cw + 1, (1,), generator=generator))
    return top, left


def paired_random_crop(
    left: Tensor,
    right: Tensor,
    disp: Tensor,
    target: T,
    size: tuple[int, int],
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor, T]:
    """Crop left image, right image, disparity and target with one random offset.

    Every input is cropped in its last two dimensions, so leading dimensions (channels, a
    batch, the (K, 3) of mode parameters) are free; the last two must agree.

    Args:
        left: Left image.
        right: Right image.
        disp: Disparity.
        target: Mode parameters (or ``None``).
        size: Crop (rows, columns).
        generator: Source of randomness (``None``: torch's global generator).

    Returns:
        The four crops (views of the inputs), ``None`` for a ``None`` target.

    Shape:
        - left, right: (..., C, H, W)
        - disp: (..., H, W)
        - target: (..., K, 3, H, W)
        - outputs: the same with (H, W) replaced by ``size``.
    """
    names = ("left", "right", "disp", "target")
    tensors = [left, right, disp, target]
    for name, t in zip(names, tensors, strict=True):
        if t is None and name == "target":
            continue
        check_tensor(name, t)
        if t.dim() < 2:
            raise ValueError(
                f"{name}: expected at least 2 dimensions (..., H, W), got shape {tuple(t.shape)}"
            )
    h, w = left.shape[-2:]
    for name, t in zip(names[1:], tensors[1:], strict=True):
        if t is not None and tuple(t.shape[-2:]) != (h, w):
            raise ValueError(
                f"{name}: expected the image size of left (H, W) = ({h}, {w}), got {tuple(t.shape[-2:])}"
            )
    ch, cw = _size(size)
    top, lft = random_crop_offset(int(h), int(w), (ch, cw), generator)
    out = [None if t is None else t[..., top : top + ch, lft : lft + cw] for t in tensors]
    return out[0], out[1], out[2], out[3]  # type: ignore[return-value]


def scale_target(params: Tensor, fx: float, *, size: tuple[int, int] | None = None) -> Tensor:
    """Rescale mode parameters for an image resized horizontally by ``fx``.

    Disparities scale with the width: ``mu`` and ``b`` of every non-empty slot are multiplied by
    ``fx`` (weights unchanged; empty slots stay (0, 0, 1)). With ``size`` the maps are also
    resampled to ``size`` by nearest neighbour, pixel-centre aligned (``"nearest-exact"``;
    mixture parameters of neighbouring pixels cannot be averaged without merging their modes).

    Args:
        params: Mode parameters (w, mu, b).
        fx: New width / old width (> 0).
        size: Optional new (rows, columns) of the maps.

    Returns:
        New parameters, same dtype and device.

    Shape:
        - params: (B, K, 3, H, W) or (K, 3, H, W)
        - output: the same, with (H, W) replaced by ``size`` if given.
    """
    p = check_floating("params", params)
    if p.dim() not in (4, 5) or p.shape[-3] != 3:
        raise ValueError(
            f"params: expected shape (B, K, 3, H, W) or (K, 3, H, W), got {tuple(p.shape)}"
        )
    check_number("fx", fx, minimum=0.0, strict_min=True)
    w = p[..., 0, :, :]
    full = w > 0
    mu = torch.where(full, p[..., 1, :, :] * fx, p[..., 1, :, :])
    b = torch.where(full, p[..., 2, :, :] * fx, p[..., 2, :, :])
    out = torch.stack((w, mu, b), dim=-3)
    if size is not None:
        nh, nw = _size(size)
        lead = out.shape[:-2]
        flat = out.reshape(1, -1, out.shape[-2], out.shape[-1])
        flat = torch.nn.functional.interpolate(flat, size=(nh, nw), mode="nearest-exact")
        out = flat.reshape(*lead, nh, nw)
    return out
