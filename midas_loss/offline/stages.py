"""The per-image stages of target generation (internal API of :mod:`midas_loss.offline`).

One image goes through three stages:

1. *inference* (:func:`run_members`): every member on the padded pair, volumes cropped back to
   the image, on the chosen device (none for a target built from the label alone, such as
   :class:`~midas_loss.adl.ADLTarget`);
2. *target construction* (:func:`build_target`, :func:`build_label_target`):
   :class:`~midas_loss.target.MidasTarget` on the volumes and the label (or the label-only
   target on the label), then the stored form (padded to ``max_clusters`` slots, cast to
   the stored dtype) with its statistics (:func:`finish_target`);
3. *writing* (:func:`write_target`): the metadata and the atomic cache file.

Stages 2 and 3 run either in the main process (the target on the device, writing in a
thread) or in the CPU worker processes of :mod:`.pipeline`; both call these functions, so
the files are the same whichever runs them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor, nn

from .._version import __version__
from ..core.slots import pad_slots
from ..io.cache import FORMAT_NAME, FORMAT_VERSION, save_target
from .inference import run_padded
from .summary import ImageStats, image_stats

__all__ = [
    "WriteSettings",
    "build_label_target",
    "build_target",
    "finish_target",
    "run_members",
    "write_target",
]


@dataclasses.dataclass(frozen=True)
class WriteSettings:
    """What the target and writing stages need besides the image (picklable, sent once to
    each worker).

    Attributes:
        settings: The run's settings stored in every file (see ``generate_targets``).
        dtype: Stored dtype, ``"float16"`` or ``"float32"``.
        compresslevel: DEFLATE level.
        pad_to: The padding multiple (for ``padded_size``; ``None``: no member ran on a
            padded input, no ``padded_size`` is written).
        members: The members' class names (empty for a target built from the label alone).
        slots: ``max_clusters`` of the target (``None``: K as built).
        label_weight: The target's ``label_weight`` (for the statistics).
        label_scale: The target's ``label_scale`` (for the statistics).
    """

    settings: dict[str, Any]
    dtype: str
    compresslevel: int
    pad_to: int | None
    members: list[str]
    slots: int | None
    label_weight: float | None
    label_scale: float | None


def run_members(
    members: list[nn.Module],
    left: Tensor,
    right: Tensor,
    dev: torch.device,
    pad_to: int,
    cast: torch.dtype | None,
    *,
    shared: bool = False,
) -> tuple[list[Tensor], int]:
    """The members' volumes of one pair, cropped to the image, and their number of bins D.

    Args:
        members: The ensemble, on ``dev``, in eval mode.
        left: Left image.
        right: Right image.
        dev: The members' device.
        pad_to: Padding multiple.
        cast: Autocast dtype (``None``: none).
        shared: Return the volumes on the CPU in shared memory (one copy straight from the
            cropped output, for a worker process); otherwise contiguous on ``dev``.

    Returns:
        ``(volumes, D)``.

    Raises:
        ValueError: A member's output is not a volume of the padded size, or the members'
            numbers of bins differ.

    Shape:
        - left, right: (3, H, W)
        - volumes: M x (1, D, H, W)
    """
    left_p, right_p = left[None].to(dev), right[None].to(dev)
    vols = []
    with torch.inference_mode():
        for k, m in enumerate(members):
            v = run_padded(m, left_p, right_p, pad_to=pad_to, cast=cast, who=f"ensemble member {k}")
            vols.append(v if shared else v.contiguous())
    if shared:  # normal (not inference) tensors, so that they can be sent to another process
        bufs = [torch.empty(v.shape, dtype=v.dtype).share_memory_() for v in vols]
        with torch.no_grad():
            for buf, v in zip(bufs, vols, strict=True):
                buf.copy_(v)
        vols = bufs
    d = vols[0].shape[1]
    for k, v in enumerate(vols[1:], start=1):
        if v.shape[1] != d:
            raise ValueError(
                f"ensemble member {k}: expected D = {d} bins like member 0, got {v.shape[1]}"
            )
    return vols, int(d)


def build_target(target: nn.Module, vols: list[Tensor], disp: Tensor) -> Tensor:
    """The target of one image, float32 on the CPU, on the volumes' device.

    Shape:
        - vols: M x (1, D, H, W)
        - disp: (H, W)
        - output: (K, 3, H, W)
    """
    with torch.inference_mode():
        params = target(vols, disp[None].to(vols[0].device, torch.float32))
    return params[0].float().cpu()


def build_label_target(target: nn.Module, disp: Tensor, dev: torch.device) -> Tensor:
    """The target of one image from its label alone (a target whose ``uses_members`` is
    False, called with no member volumes), float32 on the CPU.

    Shape:
        - disp: (H, W)
        - output: (K, 3, H, W)
    """
    with torch.inference_mode():
        params = target(None, disp[None].to(dev, torch.float32))
    return params[0].float().cpu()


def finish_target(params: Tensor, ws: WriteSettings) -> tuple[Tensor, ImageStats]:
    """The stored form of a target (padded to ``ws.slots``, in the stored dtype) and its
    statistics.

    Shape:
        - params: (K, 3, H, W)
        - output: (K', 3, H, W), K' = ``ws.slots`` when set and larger than K
    """
    if ws.slots is not None and params.shape[0] < ws.slots:
        params = pad_slots(params, ws.slots)
    stored = params.to(torch.float16 if ws.dtype == "float16" else torch.float32)
    return stored, image_stats(stored, ws.label_weight, ws.label_scale)


def write_target(
    path: str, stored: Tensor, num_bins: int, source: dict[str, str], ws: WriteSettings
) -> int:
    """Write one stored target with its metadata (atomically); returns the file's size.

    Shape:
        - stored: (K, 3, H, W)
    """
    h, w = int(stored.shape[-2]), int(stored.shape[-1])
    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "settings": ws.settings,
        "num_bins": num_bins,
        "num_slots": int(stored.shape[0]),
        "image_size": [h, w],
        "members": ws.members,
        "source": source,
    }
    if ws.pad_to is not None:
        meta["padded_size"] = [h + (-h % ws.pad_to), w + (-w % ws.pad_to)]
    return save_target(path, stored.numpy(), meta, dtype=ws.dtype, compresslevel=ws.compresslevel)
