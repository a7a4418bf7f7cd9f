"""Targets built in the training step (``MIDAS: ONLINE_ENSEMBLE``), instead of read from the
cache (internal API).

With online targets the data set reads no cache: the targets are built by
:class:`midas_loss.OnlineTarget` on the batch *after* upstream's transforms, so the transforms
that move pixels of named keys only (``RandomScale``, ``RandomFlip``, pads), refused with a
cache, are allowed: the members run on what the student sees.

Photometric transforms (``StereoColorJitter``, ``RandomErase``) run on the full images before
the crop in upstream's configs. When the pipeline has one, :class:`CleanTwin` keeps an
un-jittered copy: from the first photometric transform on, a twin of the sample (the images
copied) goes through every *other* transform with the random state the sample's own call
started from, so it is cropped, scaled, flipped and normalised exactly like the sample, and
the batch carries it under :data:`CLEAN_LEFT` / :data:`CLEAN_RIGHT`. The members see those
images, the student the jittered ones. Cost: two more images per sample and the geometric
transforms run twice on the images.

Windows (``ONLINE_WINDOWS``, on by default). The members run on a window around the crop, by
:func:`midas_loss.online.crop_window`'s rule (D more on the left, ``ONLINE_MARGIN`` around,
clipped to the image). The window is cut at the crop (:func:`window_crop`: the last geometric
transform), where the uncropped images still are: the twin starts there at the latest, the
crop's random draws are replayed on a coordinate grid (:mod:`midas_loss.openstereo.grid`),
which tells where the crop was taken and by how many rows ``Y_JITTER`` shifted the right image,
and the twin's images become the window, zero-padded to one shape per crop size, with
:data:`WINDOW_KEY` saying where the valid part and the crop lie in it. :class:`OnlineTargets`
hands :class:`~midas_loss.OnlineTarget` each sample's valid window and the crop in it.

The members' input is what ``midas-loss generate`` feeds (``ONLINE_NORMALIZE``: ImageNet
normalisation by default): :func:`input_map` undoes the config's ``NormalizeImage`` /
``NormalizeToMinusOneOne`` per channel.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..core.slots import pad_slots
from ..family import target_kind
from ..io.images import IMAGENET_MEAN, IMAGENET_STD
from ..offline.ensemble import load_ensemble
from ..offline.inference import autocast_dtype
from ..offline.stages import run_members
from ..online import OnlineTarget, crop_window
from .config import MidasConfig
from .grid import coordinate_grid, grid_window
from .targets import target_module

__all__ = [
    "CLEAN_LEFT",
    "CLEAN_RIGHT",
    "FORMAT_TRANSFORMS",
    "GEOMETRIC_TRANSFORMS",
    "PHOTOMETRIC_TRANSFORMS",
    "WINDOW_CROPS",
    "WINDOW_KEY",
    "CleanTwin",
    "OnlineTargets",
    "check_online_transforms",
    "input_map",
    "load_members",
    "online_note",
    "window_crop",
]

#: Keys of the members' images in a sample (when the pipeline jitters or the members' window
#: is cut around the crop).
CLEAN_LEFT, CLEAN_RIGHT = "midas_clean_left", "midas_clean_right"
#: Key of the members' window in a sample: (valid height, valid width, crop row, crop column)
#: in the padded window images, int64 (only with a window).
WINDOW_KEY = "midas_window"
#: Crops the members' window can be cut around (they cut every key, so a grid locates them).
WINDOW_CROPS: frozenset[str] = frozenset({"RandomCrop", "RightBottomCrop"})
#: Every transform that crops (``CropOrPad`` may pad instead, so no window follows it).
_CROPS: frozenset[str] = WINDOW_CROPS | {"CropOrPad"}
#: Transforms that change the images' values only; the members skip them.
PHOTOMETRIC_TRANSFORMS: frozenset[str] = frozenset({"StereoColorJitter", "RandomErase"})
#: Layout and scaling of the images (undone for the members by :func:`input_map`).
FORMAT_TRANSFORMS: frozenset[str] = frozenset({"TransposeImage", "ToTensor", "NormalizeImage", "NormalizeToMinusOneOne"})
#: Transforms that move pixels (the twin goes through them like the sample).
GEOMETRIC_TRANSFORMS: frozenset[str] = frozenset(
    {"RandomCrop", "RightBottomCrop", "RandomScale", "RandomSparseScale", "RandomFlip", "RightTopPad",
     "DivisiblePad", "CropOrPad"}
)


def check_online_transforms(names: Sequence[str], windows: bool = False) -> None:
    """Refuse transforms the plug-in does not know (it cannot tell whether the members should
    see them, nor how they scale the images), and with ``windows`` a pipeline whose crop the
    members' window cannot follow (:func:`window_crop`).

    Raises:
        ValueError: Naming the unknown transforms, or what follows the crop.
    """
    known = PHOTOMETRIC_TRANSFORMS | FORMAT_TRANSFORMS | GEOMETRIC_TRANSFORMS
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(
            f"DATA_CONFIG.DATA_TRANSFORM.TRAINING: expected transforms among {', '.join(sorted(known))} "
            f"with MIDAS.ONLINE_ENSEMBLE, got unknown {bad}"
        )
    if windows:
        window_crop(names)


def online_note(names: Sequence[str], spec: str, margin: int | None) -> str:
    """The start-up log line of online targets: what the members see, what is allowed
    (``margin``: the window's, or None without windows)."""
    moved = sorted({n for n in names if n in GEOMETRIC_TRANSFORMS})
    jitter = [n for n in names if n in PHOTOMETRIC_TRANSFORMS]
    seen = (
        f"members see un-jittered copies (before {', '.join(jitter)})" if jitter
        else "members see the student's images"
    )
    crops = any(n in _CROPS for n in names)
    crop = window_crop(names) if margin is not None else None
    if crop is not None:
        where = f"on a window around the {names[crop]} (D more on the left, {margin} px margin, clipped to the image)"
    elif crops:
        where = "on the crop itself (MIDAS.ONLINE_WINDOWS: false)"
    else:
        where = "on the images as they are (no crop)"
    return (
        f"online targets from {spec} (MIDAS.ONLINE_ENSEMBLE), built in the training step after the "
        f"transforms: geometric transforms allowed ({', '.join(moved) or 'none in this config'}); {seen}, "
        f"{where}"
    )


def _rng_state() -> tuple[Any, Any, Tensor]:
    return random.getstate(), np.random.get_state(), torch.get_rng_state()  # noqa: NPY002


def _set_rng(state: tuple[Any, Any, Tensor]) -> None:
    random.setstate(state[0])
    np.random.set_state(state[1])  # noqa: NPY002
    torch.set_rng_state(state[2])


def _same_rng(a: tuple[Any, Any, Tensor], b: tuple[Any, Any, Tensor]) -> bool:
    return (
        a[0] == b[0]
        and all(np.array_equal(x, y) for x, y in zip(a[1], b[1], strict=True))
        and torch.equal(a[2], b[2])
    )


def window_crop(names: Sequence[str]) -> int | None:
    """Index of the crop the members' window is cut around (``MIDAS.ONLINE_WINDOWS``): the last
    geometric transform, when it crops (:data:`WINDOW_CROPS`); None when the pipeline does
    not crop (the members see the student's images).

    Raises:
        ValueError: A geometric transform after the last crop, or a last crop that may pad
            (``CropOrPad``): the window could not follow it.
    """
    geometric = [i for i, n in enumerate(names) if n in GEOMETRIC_TRANSFORMS]
    crops = [i for i in geometric if names[i] in _CROPS]
    if not crops:
        return None
    last = crops[-1]
    after = [names[i] for i in geometric if i > last]
    if after or names[last] not in WINDOW_CROPS:
        got = f"{', '.join(after)} after {names[last]}" if after else names[last]
        raise ValueError(
            "MIDAS.ONLINE_WINDOWS: expected the crop (one of "
            f"{', '.join(sorted(WINDOW_CROPS))}) as the last geometric transform of "
            f"DATA_CONFIG.DATA_TRANSFORM.TRAINING, got {got}; set MIDAS.ONLINE_WINDOWS: false to run "
            "the members on the crop itself"
        )
    return last


class CleanTwin:
    """Runs the config's transforms and keeps un-jittered images for the members, on a window
    around the crop when ``window`` is given (see the module docstring).

    Args:
        inner: The config's transforms (OpenStereo's ``Compose``).
        window: ``(num_bins, margin)`` of the members' window (:func:`midas_loss.online.
            crop_window`), or None: the members see the crop itself.
    """

    def __init__(self, inner: Callable[[dict[str, Any]], dict[str, Any]], window: tuple[int, int] | None = None) -> None:
        self.inner = inner
        self.transforms = list(getattr(inner, "transforms", []))
        names = [type(t).__name__ for t in self.transforms]
        self.window = window
        self.crop = window_crop(names) if window is not None else None
        starts = [i for i, n in enumerate(names) if n in PHOTOMETRIC_TRANSFORMS]
        if self.crop is not None:
            starts.append(self.crop)
        self.first = min(starts, default=None)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        if self.first is None:
            return self.inner(sample)
        twin: dict[str, Any] | None = None
        where: tuple[int, int, int, int] | None = None
        for i, t in enumerate(self.transforms):
            if i == self.first:  # the crop itself reads the images only: no copy when it comes first
                copy = i != self.crop
                twin = {k: ((np.array(v, copy=True) if copy else np.asarray(v)) if k in ("left", "right") else v)
                        for k, v in sample.items()}
            if twin is None or type(t).__name__ in PHOTOMETRIC_TRANSFORMS:
                sample = t(sample)
                continue
            start = _rng_state()
            sample = t(sample)
            after = _rng_state()
            _set_rng(start)
            if i == self.crop:
                twin, where = self._cut(t, twin)
                if not _same_rng(_rng_state(), after):
                    raise RuntimeError(
                        f"MIDAS.ONLINE_WINDOWS: {type(t).__name__} drew other random numbers on a coordinate "
                        "grid than on the sample, so its crop cannot be located; set MIDAS.ONLINE_WINDOWS: false"
                    )
            else:
                twin = t(twin)
            _set_rng(after)
        assert twin is not None
        sample[CLEAN_LEFT], sample[CLEAN_RIGHT] = twin["left"], twin["right"]
        if where is not None:
            sample[WINDOW_KEY] = torch.tensor(where, dtype=torch.int64)
        return sample

    def _cut(self, crop: Callable[[dict[str, Any]], dict[str, Any]], twin: dict[str, Any]) -> tuple[
            dict[str, Any], tuple[int, int, int, int]]:
        """The members' window of ``twin``'s images around the crop ``crop`` takes (its random
        draws replayed on a coordinate grid), padded to one shape per crop size.

        Returns:
            The window images, and ``(valid height, valid width, crop row, crop column)`` in
            the padded window.
        """
        assert self.window is not None
        num_bins, margin = self.window
        height, width = np.shape(twin["left"])[:2]
        grid = coordinate_grid(height, width)
        probe = crop({"left": grid, "right": grid})
        ch, cw = np.shape(probe["left"])[:2]
        y1, x1, _, _ = grid_window(probe["left"], (ch, cw))
        dy = int(probe["right"][0, 0, 0]) - y1  # the right image's row jitter (RandomCrop Y_JITTER)
        top, lft, bot, rgt = crop_window((y1, x1, ch, cw), (height, width), num_bins, margin)
        top, bot = max(top, -dy), min(bot, height - dy)
        out: dict[str, Any] = {}
        for key, rows in (("left", slice(top, bot)), ("right", slice(top + dy, bot + dy))):
            image = np.asarray(twin[key])
            padded = np.zeros((ch + 2 * margin, cw + num_bins + 2 * margin, *image.shape[2:]), image.dtype)
            padded[: bot - top, : rgt - lft] = image[rows, lft:rgt]
            out[key] = padded
        return out, (bot - top, rgt - lft, y1 - top, x1 - lft)


def input_map(transforms: Sequence[Mapping[str, Any]], normalize: str) -> tuple[Tensor, Tensor]:
    """Per-channel ``(scale, shift)`` taking the student's input (after the config's
    transforms) to the members' input (``normalize``: ``imagenet`` or ``unit``).

    Shape:
        - scale, shift: (1, 3, 1, 1)
    """
    a, b = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)  # raw = a x + b
    for t in transforms:
        name = t.get("NAME")
        if name == "NormalizeImage":
            m = torch.tensor([float(v) for v in t["MEAN"]], dtype=torch.float64)
            s = torch.tensor([float(v) for v in t["STD"]], dtype=torch.float64)
            a, b = a * 255.0 * s, b + a * 255.0 * m
        elif name == "NormalizeToMinusOneOne":
            a, b = a * 127.5, b + a * 127.5
    a, b = a / 255.0, b / 255.0  # unit = a x + b
    if normalize == "imagenet":
        mean, std = torch.tensor(IMAGENET_MEAN, dtype=torch.float64), torch.tensor(IMAGENET_STD, dtype=torch.float64)
        a, b = a / std, (b - mean) / std
    return a.float().view(1, 3, 1, 1), b.float().view(1, 3, 1, 1)


def load_members(
    config: MidasConfig, max_disp: int, device: torch.device | str, probe: tuple[int, int]
) -> list[nn.Module]:
    """The members of ``MIDAS.ONLINE_ENSEMBLE`` on ``device``, frozen, their D checked on a
    random pair of size ``probe`` (every rank of a DDP run holds its own copy).

    Raises:
        ValueError: A spec that does not resolve, members whose D is not ``MODEL.MAX_DISP``, or
            a ``MIDAS.DISTILL_MEMBER`` that is not one of them.
    """
    spec = str(config.online_ensemble)
    members = [m.to(device).eval().requires_grad_(False) for m in load_ensemble(spec)]
    if config.target == "kd" and not config.distill_member < len(members):
        raise ValueError(
            f"MIDAS.DISTILL_MEMBER: expected the index of one of the {len(members)} members of {spec} "
            f"(0 to {len(members) - 1}), got {config.distill_member}"
        )
    gen = torch.Generator().manual_seed(0)
    left = torch.rand(3, *probe, generator=gen).to(device)
    with torch.inference_mode():
        try:
            _, d = run_members(members, left, torch.roll(left, -2, -1), torch.device(device), 32,
                               autocast_dtype(config.online_precision))  # type: ignore[arg-type]
        except ValueError as e:
            raise ValueError(f"MIDAS.ONLINE_ENSEMBLE: the members of {spec} failed the start-up check: {e}") from e
    if d != max_disp:
        raise ValueError(
            f"MIDAS.ONLINE_ENSEMBLE: expected members with D = MODEL.MAX_DISP = {max_disp} bins, "
            f"{spec} gives {d}"
        )
    return members


class OnlineTargets:
    """Builds the target of a training batch from the members (called by the loss).

    Args:
        members: The frozen members, on the training device.
        config: The ``MIDAS:`` section (target, preset, precision, normalisation, slots, margin).
        max_disp: ``MODEL.MAX_DISP``.
        transforms: The config's ``DATA_TRANSFORM.TRAINING`` list (for :func:`input_map`).

    Attributes:
        target: The construction (``MIDAS.TARGET``: :func:`~midas_loss.openstereo.targets.
            target_module`), which the loss reads to pick its kind's loss.

    Shape:
        - input_data["left"], ["right"] (or the members' copies): (B, 3, h, w); the members'
          copies on windows: (B, 3, h + 2 margin, w + D + 2 margin), with
          input_data[WINDOW_KEY]: (B, 4)
        - input_data["disp"]: (B, h, w)
        - output: (B, K, 3, h, w) mode parameters (``midas``), or (B, D, h, w) dense
          (distillation), float32, on the images' device
    """

    def __init__(
        self, members: Sequence[nn.Module], config: MidasConfig, max_disp: int, transforms: Sequence[Mapping[str, Any]]
    ) -> None:
        self.config = config
        self.target = target_module(config, max_disp)
        self.online = OnlineTarget(
            list(members), num_bins=max_disp, target=self.target,
            margin=config.online_margin, precision=config.online_precision,  # type: ignore[arg-type]
            target_batch_size=config.online_target_batch,
        )
        self.scale, self.shift = input_map(transforms, config.online_normalize)

    def __call__(self, input_data: Mapping[str, Any]) -> Tensor:
        left = input_data.get(CLEAN_LEFT, input_data["left"])
        right = input_data.get(CLEAN_RIGHT, input_data["right"])
        scale, shift = self.scale.to(left.device), self.shift.to(left.device)
        disp = input_data["disp"].float()
        if disp.dim() == 4:
            disp = disp.squeeze(1)
        left, right = left.float() * scale + shift, right.float() * scale + shift
        if WINDOW_KEY not in input_data:
            params = self.online(left, right, disp)
        else:  # each sample's valid window, and the crop in it
            h, w = int(disp.shape[-2]), int(disp.shape[-1])
            where = [tuple(int(v) for v in row) for row in input_data[WINDOW_KEY].tolist()]
            params = self.online(
                [left[i, :, :vh, :vw] for i, (vh, vw, _, _) in enumerate(where)],
                [right[i, :, :vh, :vw] for i, (vh, vw, _, _) in enumerate(where)],
                disp, [(cy, cx, h, w) for _, _, cy, cx in where],
            )
        if target_kind(self.target) == "dense":
            return params
        return pad_slots(params, self.config.num_slots or max(1, int(params.shape[1])))
