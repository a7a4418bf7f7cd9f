"""Cached targets in the upstream data loaders: file names, training crops, collation
(``--midas-online``'s entries: :func:`~midas_loss.adapters.online.online_sample`)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from torch import Tensor
from torch.utils.data import default_collate

from ..core.slots import pad_slots
from ..io.cache import load_target
from .keys import find_target, target_file
from .online import online_sample

__all__ = ["TARGET_KEY", "collate", "load_crop", "online_sample", "target_file"]

#: Key of the target in the dict samples of the patched GwcNet / PCWNet datasets.
TARGET_KEY = "midas_target"


def load_crop(
    cache: str | os.PathLike[str],
    disp_path: str,
    *,
    root: str = "",
    top: int,
    left: int,
    height: int,
    width: int,
) -> Tensor:
    """Mode parameters of a training crop: the cached target of ``disp_path`` cut to the
    window the images and disparity were cut to (image row order, like the upstream readers'
    flipped PFMs).

    The file is :func:`~midas_loss.adapters.keys.find_target`'s: the one ``disp_path`` mirrors
    to, or the one with its layout-independent sample key (a cache generated from another
    repository's layout of the same SceneFlow copy).

    Shape:
        - output: (K, 3, height, width)
    """
    return load_target(find_target(cache, disp_path, root), crop=(top, left, height, width))


def _padded(targets: list[Tensor]) -> list[Tensor]:
    k = max(int(t.shape[0]) for t in targets)
    return [pad_slots(t, k) for t in targets]


def collate(batch: list[Any]) -> Any:
    """``default_collate`` after padding the samples' targets with empty slots to one K.

    Samples are tuples whose 4th item is the target (PSMNet) or dicts with a ``"midas_target"``
    entry (GwcNet, PCWNet); samples without a target, or with ``--midas-online``'s entries
    (:func:`~midas_loss.adapters.online.online_sample`) in its place, are collated as they are.

    Shape:
        - each target: (K_i, 3, H, W)
        - collated target: (B, max K_i, 3, H, W)
    """
    if batch and isinstance(batch[0], Mapping) and isinstance(batch[0].get(TARGET_KEY), Tensor):
        padded = _padded([s[TARGET_KEY] for s in batch])
        batch = [{**s, TARGET_KEY: t} for s, t in zip(batch, padded, strict=True)]
    elif batch and isinstance(batch[0], tuple) and len(batch[0]) == 4 and isinstance(batch[0][3], Tensor):
        padded = _padded([s[3] for s in batch])
        batch = [(*s[:3], t) for s, t in zip(batch, padded, strict=True)]
    return default_collate(batch)
