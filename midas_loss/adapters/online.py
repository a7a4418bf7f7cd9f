"""``--midas-online ENSEMBLE_SPEC``: targets built by the members in the training step (internal
API): MIDAS's (``--loss midas``) or a dense distillation target (``--loss distill``, see
:mod:`~midas_loss.adapters.baselines`).

Instead of reading a cached target, the patched SceneFlow datasets return, under the key the
cached target uses (``"midas_target"``; PSMNet: the 4th item of its tuple), what the target is
built from (:func:`online_sample`): the uncropped left and right images as the files hold them
(uint8, before any photometric augmentation: PCWNet's colour jitter and its right-image
occlusion apply to the student's images only) and the window the training crop was cut from.
In the training step, before the student's forward, :func:`online_target` normalises the images
like the upstream loaders (ImageNet mean and std), runs the frozen members of
:func:`build_online` on a window around each crop (:class:`~midas_loss.OnlineTarget`) and builds
the target of the crop's label (its target module's), on the label's device.

Under ``nn.DataParallel`` the target is built once, on the output device, for the whole batch
(its rows then go to each replica, as a cached target's do); under DDP every process builds its
own :class:`~midas_loss.OnlineTarget` and so holds the members (frozen: no gradients, not in
the optimizer, not in the student's checkpoints).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..core.checks import check_choice, check_number
from ..io.images import IMAGENET_MEAN, IMAGENET_STD
from ..offline.ensemble import load_ensemble
from ..offline.inference import PRECISIONS
from ..online import OnlineTarget
from ..target import MidasTarget

__all__ = ["ONLINE_KEYS", "ONLINE_OPTIONS", "build_online", "online_options", "online_sample", "online_target"]

#: The entries of :func:`online_sample` (collated by ``default_collate`` into a batch).
ONLINE_KEYS: tuple[str, ...] = ("left", "right", "crop")


def _uint8_image(image: Any, name: str) -> Tensor:
    a = np.array(image, dtype=np.uint8, copy=True)  # PIL image or array; a copy (PIL views are read-only)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name}: expected an RGB image (H, W, 3), got shape {tuple(a.shape)}")
    return torch.from_numpy(a)


def online_sample(left: Any, right: Any, window: tuple[int, int, int, int]) -> dict[str, Tensor]:
    """What a patched dataset returns for ``--midas-online``: the uncropped images and the crop.

    Args:
        left: The uncropped left RGB image as read (a PIL image or a uint8 array), before any
            photometric augmentation.
        right: The uncropped right RGB image, as ``left``.
        window: ``(top, left, height, width)`` of the training crop in them.

    Returns:
        ``{"left": uint8 (H, W, 3), "right": uint8 (H, W, 3), "crop": int64 (4,)}``.

    Raises:
        ValueError: Images that are not RGB or differ in size, or a window outside them.
    """
    lft, rgt = _uint8_image(left, "left"), _uint8_image(right, "right")
    if lft.shape != rgt.shape:
        raise ValueError(f"right: expected the size of left {tuple(lft.shape)}, got {tuple(rgt.shape)}")
    y0, x0, h, w = (int(v) for v in window)
    height, width = int(lft.shape[0]), int(lft.shape[1])
    if y0 < 0 or x0 < 0 or h < 1 or w < 1 or y0 + h > height or x0 + w > width:
        raise ValueError(f"window: expected a crop inside the {height}x{width} image, got {tuple(window)}")
    return {"left": lft, "right": rgt, "crop": torch.tensor([y0, x0, h, w], dtype=torch.int64)}


#: The options of ``--midas-online`` in the patched ``main.py``: flag -> (the parsed
#: argument's name, :class:`~midas_loss.OnlineTarget`'s keyword); None (not given) leaves
#: ``OnlineTarget``'s default.
ONLINE_OPTIONS: dict[str, tuple[str, str]] = {
    "--midas-online-margin": ("midas_online_margin", "margin"),
    "--midas-online-precision": ("midas_online_precision", "precision"),
    "--midas-online-target-batch": ("midas_online_target_batch", "target_batch_size"),
}


def online_options(args: Any) -> dict[str, Any]:
    """:class:`~midas_loss.OnlineTarget`'s keywords from the parsed ``--midas-online-*`` flags
    that were given.

    Raises:
        ValueError: A value out of range, naming the flag.
    """
    out: dict[str, Any] = {}
    for flag, (name, keyword) in ONLINE_OPTIONS.items():
        value = getattr(args, name, None)
        if value is None:
            continue
        if keyword == "precision":
            out[keyword] = check_choice(flag, value, PRECISIONS)
        else:
            out[keyword] = int(check_number(flag, value, minimum=1 if keyword == "target_batch_size" else 0,
                                            integer=True))
    return out


def build_online(
    spec: str, *, maxdisp: int, preset: str = "paper", target: nn.Module | None = None, **kwargs: Any
) -> OnlineTarget:
    """The :class:`~midas_loss.OnlineTarget` of ``--midas-online SPEC``.

    Args:
        spec: An ensemble spec (``path/to/file.py:fn`` or ``package.module:fn``), as for
            ``midas-loss generate --ensemble`` (:func:`~midas_loss.offline.ensemble.load_ensemble`);
            the adapters' members load their checkpoints with ``weights_only=True``.
        maxdisp: The student's D (``--maxdisp``); members of another D are refused when they
            first run.
        preset: ``--preset`` (the construction of the default target and the loss's
            valid-pixel rule).
        target: The target module (:func:`~midas_loss.adapters.baselines.loss_target`; None:
            ``MidasTarget(preset=preset)``).
        **kwargs: Passed to :class:`~midas_loss.OnlineTarget` (``margin``, ``pad_to``,
            ``precision``).

    Raises:
        ValueError, TypeError: A spec that does not resolve to members (see ``load_ensemble``).
    """
    if target is None:
        target = MidasTarget(preset=preset)
    return OnlineTarget(load_ensemble(spec), num_bins=maxdisp, target=target, **kwargs)  # type: ignore[arg-type]


def _normalised(images: Tensor, device: torch.device) -> Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 on ``device``, as ToTensor + Normalize."""
    x = images.to(device, non_blocking=True).permute(0, 3, 1, 2).float().div_(255.0)
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return x.sub_(mean).div_(std)


def online_target(online: OnlineTarget, batch: Mapping[str, Tensor], disp: Tensor) -> Tensor:
    """Build the target of a training batch from the collated :func:`online_sample` entries.

    The members run on ``disp``'s device (moved there on the first call).

    Args:
        online: The target builder (:func:`build_online`).
        batch: The collated entries (``"left"``, ``"right"``, ``"crop"``).
        disp: The label of the crops the student sees.

    Returns:
        The target (parameters, or dense for a dense target module), on ``disp``'s device.

    Raises:
        ValueError: Missing entries, or crops that do not fit ``disp`` (see ``OnlineTarget``).

    Shape:
        - batch["left"], batch["right"]: (B, H, W, 3) uint8; batch["crop"]: (B, 4)
        - disp: (B, h, w) or (B, 1, h, w)
        - output: (B, K, 3, h, w), or (B, D, h, w) for a dense target
    """
    missing = [k for k in ONLINE_KEYS if k not in batch]
    if missing:
        raise ValueError(
            f"target: expected the --midas-online entries {list(ONLINE_KEYS)} of the patched dataset, "
            f"got {sorted(batch)} (is the dataset patched, and given midas_online=True?)"
        )
    if disp.dim() == 4 and disp.shape[1] == 1:
        disp = disp[:, 0]
    device = disp.device
    held = next(iter(online.parameters()), None)
    if held is None:
        held = next(iter(online.buffers()), None)
    if held is not None and held.device != device:
        online.to(device)
    crops = [tuple(int(v) for v in c) for c in batch["crop"].tolist()]
    left, right = _normalised(batch["left"], device), _normalised(batch["right"], device)
    return online(left, right, disp, crops)  # type: ignore[arg-type]
