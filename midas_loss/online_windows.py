"""Where :class:`~midas_loss.OnlineTarget`'s members run: one window per sample, grouped by size.

A crop ``(y0, x0, h, w)`` needs its members' window: ``margin`` pixels around it on every side
and D more on the left (the disparity range), ``(h + 2 margin) x (w + D + 2 margin)`` pixels.
Near a border that window leaves the image. :func:`crop_window` clips it (the window shrinks);
:func:`shifted_window` moves it inside the image (the window keeps its size, and still holds
the clipped one, so the crop keeps at least the clipped window's context on every side). With
shifted windows every sample of a batch of one image size has a window of one size, and the
members run once on the stacked windows: one call per member and step, not one per sample.
:func:`plan_windows` groups the samples whose windows still differ in size (images smaller than
the window, mixed image sizes).

Everything here works on host integers (the crops a data loader drew) and on tensor views: no
value is read back from a device, and the only kernel per image side and group is one stack.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal, get_args

import torch
from torch import Tensor

__all__ = [
    "WINDOWS", "WindowGroup", "WindowRule", "crop_window", "cut", "plan_windows", "shifted_window", "stack_windows",
]

WindowRule = Literal["shifted", "clipped"]
#: The ``windows`` choices of :class:`~midas_loss.OnlineTarget`.
WINDOWS: tuple[str, ...] = get_args(WindowRule)

Crop = tuple[int, int, int, int]


def crop_window(crop: Crop, image_size: tuple[int, int], num_bins: int, margin: int) -> Crop:
    """The window around one crop, clipped to the image: ``(top, left, bottom, right)``,
    exclusive ends, in image pixels.

    Args:
        crop: ``(y0, x0, h, w)``: the crop's top-left corner and size.
        image_size: ``(H, W)`` of the uncropped image.
        num_bins: The members' disparity range D (pixels at the image's resolution).
        margin: Receptive-field margin in pixels, on every side (and beyond D on the left).

    Returns:
        The window, clipped to the image.
    """
    y0, x0, h, w = crop
    height, width = image_size
    return max(0, y0 - margin), max(0, x0 - num_bins - margin), min(height, y0 + h + margin), min(width, x0 + w + margin)


def shifted_window(crop: Crop, image_size: tuple[int, int], num_bins: int, margin: int) -> Crop:
    """The window around one crop, of the full size ``(h + 2 margin) x (w + D + 2 margin)``
    (at most the image's), moved inside the image: ``(top, left, bottom, right)``.

    It holds :func:`crop_window`'s window; it equals it wherever that one is not clipped.

    Args:
        crop: ``(y0, x0, h, w)``: the crop's top-left corner and size.
        image_size: ``(H, W)`` of the uncropped image.
        num_bins: The members' disparity range D.
        margin: Receptive-field margin in pixels.

    Returns:
        The window, inside the image.
    """
    y0, x0, h, w = crop
    height, width = image_size
    wh, ww = min(height, h + 2 * margin), min(width, w + num_bins + 2 * margin)
    top = min(max(y0 - margin, 0), height - wh)
    left = min(max(x0 - num_bins - margin, 0), width - ww)
    return top, left, top + wh, left + ww


@dataclasses.dataclass(frozen=True)
class WindowGroup:
    """Samples whose windows have one size: the members run once on their stacked windows.

    Attributes:
        samples: The samples' indices in the batch, ascending.
        windows: Each sample's window ``(top, left, bottom, right)`` in its image.
        offsets: Each sample's crop corner ``(row, column)`` inside its window.
        whole: Every window is its whole image (no cut needed).
    """

    samples: tuple[int, ...]
    windows: tuple[Crop, ...]
    offsets: tuple[tuple[int, int], ...]
    whole: bool

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)`` of the group's windows."""
        top, left, bottom, right = self.windows[0]
        return bottom - top, right - left


def plan_windows(
    image_sizes: Sequence[tuple[int, int]],
    crops: Sequence[Crop],
    num_bins: int,
    margin: int,
    rule: WindowRule = "shifted",
) -> list[WindowGroup]:
    """The batch's windows, grouped by size (groups in the order of their first sample).

    Args:
        image_sizes: ``(H_i, W_i)`` of each sample's image.
        crops: Each sample's crop ``(y0, x0, h, w)`` in its image (inside it: checked by the
            caller).
        num_bins: The members' D.
        margin: Receptive-field margin.
        rule: ``"shifted"`` (:func:`shifted_window`) or ``"clipped"`` (:func:`crop_window`).

    Returns:
        One :class:`WindowGroup` per window size.
    """
    make = shifted_window if rule == "shifted" else crop_window
    by_size: dict[tuple[int, int], list[tuple[int, Crop, tuple[int, int], bool]]] = {}
    for i, (size, crop) in enumerate(zip(image_sizes, crops, strict=True)):
        top, left, bottom, right = make(tuple(int(v) for v in crop), size, num_bins, margin)  # type: ignore[arg-type]
        whole = (top, left, bottom, right) == (0, 0, *size)
        entry = (i, (top, left, bottom, right), (int(crop[0]) - top, int(crop[1]) - left), whole)
        by_size.setdefault((bottom - top, right - left), []).append(entry)
    return [
        WindowGroup(
            samples=tuple(e[0] for e in group),
            windows=tuple(e[1] for e in group),
            offsets=tuple(e[2] for e in group),
            whole=all(e[3] for e in group),
        )
        for group in by_size.values()
    ]


def cut(x: Tensor, corner: tuple[int, int], size: tuple[int, int], index: int | None = None) -> Tensor:
    """A view of the ``size`` block at ``corner`` of the last two dimensions (of ``x[index]``
    when ``index`` is given): one ATen operation (``as_strided``), whatever the dimensions.

    Raises:
        ValueError: A block or index outside ``x``.

    Shape:
        - x: (..., H, W), or (N, ..., H, W) with ``index``
        - output: (..., h, w)
    """
    (r, c), (h, w) = corner, size
    if r < 0 or c < 0 or r + h > x.shape[-2] or c + w > x.shape[-1]:
        raise ValueError(f"corner: expected a {h}x{w} block inside {tuple(x.shape[-2:])}, got {(r, c)}")
    offset = x.storage_offset() + r * x.stride(-2) + c * x.stride(-1)
    shape, stride = list(x.shape[:-2]), list(x.stride()[:-2])
    if index is not None:
        if not 0 <= index < x.shape[0]:
            raise ValueError(f"index: expected 0 <= index < {x.shape[0]}, got {index}")
        offset += index * x.stride(0)
        shape, stride = shape[1:], stride[1:]
    return x.as_strided((*shape, h, w), (*stride, *x.stride()[-2:]), offset)


def stack_windows(images: Tensor | Sequence[Tensor], group: WindowGroup) -> Tensor:
    """The group's windows of ``images``, stacked: one view per sample and one copy (none when
    the group is a whole batch of whole images).

    Shape:
        - images: (B, 3, H, W), or B x (3, H_i, W_i)
        - output: (G, 3, h, w), G the group's samples, (h, w) its window size
    """
    size = group.size
    batch = isinstance(images, Tensor)
    if batch and group.whole and len(group.samples) == images.shape[0]:
        return images
    views = [
        cut(images, (win[0], win[1]), size, i) if batch else cut(images[i], (win[0], win[1]), size)
        for i, win in zip(group.samples, group.windows, strict=True)
    ]
    return torch.stack(views)
