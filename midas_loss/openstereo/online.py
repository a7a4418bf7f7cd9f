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
images, the student the jittered ones. Cost: two more images of the crop's size per sample and
the geometric transforms run twice on the images.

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
from ..io.images import IMAGENET_MEAN, IMAGENET_STD
from ..offline.ensemble import load_ensemble
from ..offline.inference import autocast_dtype
from ..offline.stages import run_members
from ..online import OnlineTarget
from ..target import MidasTarget
from .config import MidasConfig

__all__ = [
    "CLEAN_LEFT",
    "CLEAN_RIGHT",
    "FORMAT_TRANSFORMS",
    "GEOMETRIC_TRANSFORMS",
    "PHOTOMETRIC_TRANSFORMS",
    "CleanTwin",
    "OnlineTargets",
    "check_online_transforms",
    "input_map",
    "load_members",
    "online_note",
]

#: Keys of the un-jittered images in a sample (only when the pipeline jitters).
CLEAN_LEFT, CLEAN_RIGHT = "midas_clean_left", "midas_clean_right"
#: Transforms that change the images' values only; the members skip them.
PHOTOMETRIC_TRANSFORMS: frozenset[str] = frozenset({"StereoColorJitter", "RandomErase"})
#: Layout and scaling of the images (undone for the members by :func:`input_map`).
FORMAT_TRANSFORMS: frozenset[str] = frozenset({"TransposeImage", "ToTensor", "NormalizeImage", "NormalizeToMinusOneOne"})
#: Transforms that move pixels (the twin goes through them like the sample).
GEOMETRIC_TRANSFORMS: frozenset[str] = frozenset(
    {"RandomCrop", "RightBottomCrop", "RandomScale", "RandomSparseScale", "RandomFlip", "RightTopPad",
     "DivisiblePad", "CropOrPad"}
)


def check_online_transforms(names: Sequence[str]) -> None:
    """Refuse transforms the plug-in does not know (it cannot tell whether the members should
    see them, nor how they scale the images).

    Raises:
        ValueError: Naming the unknown transforms.
    """
    known = PHOTOMETRIC_TRANSFORMS | FORMAT_TRANSFORMS | GEOMETRIC_TRANSFORMS
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(
            f"DATA_CONFIG.DATA_TRANSFORM.TRAINING: expected transforms among {', '.join(sorted(known))} "
            f"with MIDAS.ONLINE_ENSEMBLE, got unknown {bad}"
        )


def online_note(names: Sequence[str], spec: str) -> str:
    """The start-up log line of online targets: what the members see, what is allowed."""
    moved = sorted({n for n in names if n in GEOMETRIC_TRANSFORMS})
    jitter = [n for n in names if n in PHOTOMETRIC_TRANSFORMS]
    seen = (
        f"members see un-jittered copies (before {', '.join(jitter)})" if jitter
        else "members see the student's images"
    )
    return (
        f"online targets from {spec} (MIDAS.ONLINE_ENSEMBLE), built in the training step after the "
        f"transforms: geometric transforms allowed ({', '.join(moved) or 'none in this config'}); {seen}"
    )


def _rng_state() -> tuple[Any, Any, Tensor]:
    return random.getstate(), np.random.get_state(), torch.get_rng_state()  # noqa: NPY002


def _set_rng(state: tuple[Any, Any, Tensor]) -> None:
    random.setstate(state[0])
    np.random.set_state(state[1])  # noqa: NPY002
    torch.set_rng_state(state[2])


class CleanTwin:
    """Runs the config's transforms and keeps un-jittered images (see the module docstring)."""

    def __init__(self, inner: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        self.inner = inner
        self.transforms = list(getattr(inner, "transforms", []))
        names = [type(t).__name__ for t in self.transforms]
        self.first = next((i for i, n in enumerate(names) if n in PHOTOMETRIC_TRANSFORMS), None)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        if self.first is None:
            return self.inner(sample)
        twin: dict[str, Any] | None = None
        for i, t in enumerate(self.transforms):
            if i == self.first:
                twin = {k: (np.array(v, copy=True) if k in ("left", "right") else v) for k, v in sample.items()}
            if twin is None or type(t).__name__ in PHOTOMETRIC_TRANSFORMS:
                sample = t(sample)
                continue
            start = _rng_state()
            sample = t(sample)
            after = _rng_state()
            _set_rng(start)
            twin = t(twin)
            _set_rng(after)
        assert twin is not None
        sample[CLEAN_LEFT], sample[CLEAN_RIGHT] = twin["left"], twin["right"]
        return sample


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
        ValueError: A spec that does not resolve, or members whose D is not ``MODEL.MAX_DISP``.
    """
    spec = str(config.online_ensemble)
    members = [m.to(device).eval().requires_grad_(False) for m in load_ensemble(spec)]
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
        config: The ``MIDAS:`` section (preset, precision, normalisation, slots).
        max_disp: ``MODEL.MAX_DISP``.
        transforms: The config's ``DATA_TRANSFORM.TRAINING`` list (for :func:`input_map`).

    Shape:
        - input_data["left"], ["right"] (or the clean copies): (B, 3, H, W)
        - input_data["disp"]: (B, H, W)
        - output: (B, K, 3, H, W), float32, on the images' device
    """

    def __init__(
        self, members: Sequence[nn.Module], config: MidasConfig, max_disp: int, transforms: Sequence[Mapping[str, Any]]
    ) -> None:
        self.config = config
        self.online = OnlineTarget(
            list(members), num_bins=max_disp, target=MidasTarget(preset=config.preset),  # type: ignore[arg-type]
            precision=config.online_precision,  # type: ignore[arg-type]
        )
        self.scale, self.shift = input_map(transforms, config.online_normalize)

    def __call__(self, input_data: Mapping[str, Any]) -> Tensor:
        left = input_data.get(CLEAN_LEFT, input_data["left"])
        right = input_data.get(CLEAN_RIGHT, input_data["right"])
        scale, shift = self.scale.to(left.device), self.shift.to(left.device)
        disp = input_data["disp"].float()
        if disp.dim() == 4:
            disp = disp.squeeze(1)
        params = self.online(left.float() * scale + shift, right.float() * scale + shift, disp)
        return pad_slots(params, self.config.num_slots or max(1, int(params.shape[1])))
