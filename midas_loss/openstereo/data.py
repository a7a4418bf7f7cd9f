"""Cached targets in OpenStereo's SceneFlow data set (internal API).

:func:`target_dataset` derives a data set class from OpenStereo's ``SceneFlowDataset`` that is
registered under the same name (configs and ``DATA_PATH`` stay as they are). In training it
adds a coordinate grid (H, W, 2) to each sample before the config's transforms run; the
transforms crop it like every (H, W, ...) array, so afterwards the grid *is* the window the
images and the disparity were cut to. The target is then read from the cache for exactly that
window (:func:`midas_loss.load_target` with ``crop``) and checked against the grid, and the
sample gets it under :data:`~midas_loss.openstereo.loss.TARGET_KEY` as (K, 3, h, w). In
evaluation no target is read.

Transforms that move pixels of named keys only (scaling, flips, padding) would leave the
target behind; :func:`check_transforms` refuses them at start-up. :func:`pad_collate` pads the
targets of a batch to one K before OpenStereo's own collate function.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..adapters.cachecheck import CacheNames, CacheReport
from ..adapters.cachecheck import check_cache as adapter_check
from ..adapters.keys import find_target
from ..core.slots import pad_slots
from ..io import CacheFileError, load_target, read_target_shape
from .config import MidasConfig
from .grid import GRID_KEY, coordinate_grid, grid_window
from .loss import TARGET_KEY
from .online import CleanTwin, check_online_transforms

__all__ = [
    "ALIGNED_TRANSFORMS",
    "CACHE_DATASET",
    "OPENSTEREO_NAMES",
    "REFUSED_TRANSFORMS",
    "cache_file_for",
    "check_cache",
    "check_datasets",
    "check_transforms",
    "online_dataset",
    "pad_collate",
    "target_dataset",
]

#: Transforms of the pinned commit that keep every (H, W, ...) array aligned: crops of all keys,
#: and changes of pixel values (colour, normalisation, erasing) or of layout of the images only.
ALIGNED_TRANSFORMS: frozenset[str] = frozenset(
    {
        "RandomCrop",
        "RightBottomCrop",
        "TransposeImage",
        "ToTensor",
        "NormalizeImage",
        "NormalizeToMinusOneOne",
        "StereoColorJitter",
        "RandomErase",
    }
)

#: Transforms that move pixels of named keys only, with the reason.
REFUSED_TRANSFORMS: dict[str, str] = {
    "RandomScale": "resizes the images and the disparity only",
    "RandomSparseScale": "resizes the images and the disparity only",
    "RandomFlip": "flips the images and the disparity only",
    "RightTopPad": "pads the images, disparity and masks only",
    "DivisiblePad": "pads the images, disparity and masks only",
    "CropOrPad": "may pad the images, disparity and masks only",
}


def check_transforms(names: Sequence[str]) -> None:
    """Refuse a training pipeline that would move pixels without the target.

    Raises:
        ValueError: Naming each refused transform and why (unknown names are refused too:
            nothing says they keep the target aligned).
    """
    bad = []
    for n in names:
        if n in ALIGNED_TRANSFORMS:
            continue
        why = REFUSED_TRANSFORMS.get(n, "is not known to keep extra (H, W, ...) arrays aligned")
        bad.append(f"{n} ({why})")
    if bad:
        raise ValueError(
            "DATA_CONFIG.DATA_TRANSFORM.TRAINING: expected transforms that keep the cached "
            f"target aligned ({', '.join(sorted(ALIGNED_TRANSFORMS))}), got {'; '.join(bad)}"
        )


def cache_file_for(cache_dir: str, root: str, disp_path: str) -> str:
    """The cache file of a sample (``disp_path`` relative to the data set's ``DATA_PATH``, as
    in OpenStereo's split files): the file ``midas-loss generate --root DATA_PATH --out
    CACHE_DIR`` wrote for it, found as the adapters find theirs
    (:func:`midas_loss.adapters.keys.find_target`): the mirrored path when it exists, else the
    one file with the same layout-independent sample key, so one cache serves OpenStereo and
    the three research repositories. The one place that maps a sample to its cache file.

    Raises:
        CacheFileError: No file for the sample.
    """
    return find_target(cache_dir, os.path.join(root, disp_path), root)


#: How the cache check's messages name the settings in OpenStereo.
OPENSTEREO_NAMES = CacheNames(
    cache="MIDAS.CACHE_DIR", maxdisp="MODEL.MAX_DISP", preset="MIDAS.PRESET",
    generate="midas-loss generate --root DATA_PATH",
)


def check_cache(cache_dir: str, root: str, disp_paths: Sequence[str], num_bins: int, preset: str) -> CacheReport:
    """Start-up check of the cache files of every training sample, from their metadata (no
    target decoded): each sample has a readable file, generated for ``num_bins`` bins with
    ``preset`` by this package's target algorithm of that preset, holding MIDAS targets (the
    cache is read with ``MIDAS.TARGET: midas`` only: an ADL cache of ``midas-loss generate
    --target adl`` is refused, its weights would be rendered normalised); the adapters' check
    (:func:`midas_loss.adapters.cachecheck.check_cache`), with OpenStereo's names. Files without
    metadata (the authors' release) are not judged.

    Args:
        cache_dir: ``MIDAS.CACHE_DIR``.
        root: The data set's ``DATA_PATH``.
        disp_paths: The samples' disparity paths relative to ``root`` (the split file's third
            column).
        num_bins: ``MODEL.MAX_DISP``.
        preset: ``MIDAS.PRESET``.

    Returns:
        The report (no problems).

    Raises:
        ValueError: The problems, one per line, each naming the setting and the fix.
    """
    report = adapter_check(cache_dir, [os.path.join(root, d) for d in disp_paths], root=root, maxdisp=num_bins,
                           preset=preset, names=OPENSTEREO_NAMES, target="midas")
    problems = report.problems()
    if problems:
        raise ValueError("\n".join(problems))
    return report


class _WithGrid:
    """Runs the config's transforms on a sample that carries a coordinate grid."""

    def __init__(self, inner: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        self.inner = inner
        self.transforms = getattr(inner, "transforms", [])
        self.size: tuple[int, int] = (0, 0)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        h, w = np.shape(sample["left"])[:2]
        self.size = (int(h), int(w))
        sample[GRID_KEY] = coordinate_grid(int(h), int(w))
        return self.inner(sample)


#: The data set whose cached targets the plug-in reads (the cache mirrors its split files).
CACHE_DATASET = "SceneFlowDataset"


def check_datasets(names: Sequence[str], config: MidasConfig) -> None:
    """Refuse training data sets that cannot get the targets ``config`` asks for: with a
    cache, only :data:`CACHE_DATASET` reads them; online targets and targets from the label
    (``MIDAS.TARGET: adl``) work with any data set.

    Raises:
        ValueError: Naming the data sets and the way out.
    """
    other = sorted({n for n in names if n != CACHE_DATASET})
    if config.source == "cache" and other:
        raise ValueError(
            f"MIDAS.CACHE_DIR: expected DATA_CONFIG.DATA_INFOS of {CACHE_DATASET} only (the data set "
            f"whose cached targets the plug-in reads), got {other}; build the targets in the training "
            "step with MIDAS.ONLINE_ENSEMBLE instead"
        )


def online_dataset(base: type, config: MidasConfig, num_bins: int) -> type:
    """A subclass of any OpenStereo data set for ``MIDAS.ONLINE_ENSEMBLE``: in training, its
    transforms keep the members' un-jittered images, on a window around the crop
    (:class:`~midas_loss.openstereo.online.CleanTwin`); no target is read.

    Args:
        base: OpenStereo's class (``stereo.datasets.__all__[DATASET]``).
        config: The ``MIDAS:`` section.
        num_bins: ``MODEL.MAX_DISP`` (the window's extra width on the left).

    Returns:
        The class, to register under the same name.
    """

    class MidasOnlineDataset(base):  # type: ignore[misc, valid-type]
        midas = config

        def __init__(self, data_info: Any, data_cfg: Any, mode: str) -> None:
            super().__init__(data_info, data_cfg, mode)
            if mode == "training" and self.transform is not None:
                check_online_transforms([type(t).__name__ for t in getattr(self.transform, "transforms", [])],
                                        config.online_windows)
                window = (num_bins, config.online_margin) if config.online_windows else None
                self.transform = CleanTwin(self.transform, window)  # targets are built in the training step

    MidasOnlineDataset.__name__ = MidasOnlineDataset.__qualname__ = base.__name__
    return MidasOnlineDataset


def target_dataset(base: type, config: MidasConfig, num_bins: int) -> type:
    """A subclass of OpenStereo's ``SceneFlowDataset`` that also yields the cached targets
    (``MIDAS.CACHE_DIR``; online targets use :func:`online_dataset`).

    Args:
        base: OpenStereo's class (``stereo.datasets.__all__["SceneFlowDataset"]``).
        config: The ``MIDAS:`` section.
        num_bins: ``MODEL.MAX_DISP`` (checked against the cache's metadata).

    Returns:
        The class, to register under the same name.
    """

    class MidasSceneFlowDataset(base):  # type: ignore[misc, valid-type]
        midas = config

        def __init__(self, data_info: Any, data_cfg: Any, mode: str) -> None:
            super().__init__(data_info, data_cfg, mode)
            self.midas_targets = mode == "training" and self.transform is not None
            if self.midas_targets:
                check_transforms([type(t).__name__ for t in getattr(self.transform, "transforms", [])])
                self.transform = _WithGrid(self.transform)
                check_cache(str(config.cache_dir), self.root, [item[2] for item in self.data_list], num_bins,
                            config.preset)

        def midas_cache_file(self, idx: int) -> str:
            return cache_file_for(str(self.midas.cache_dir), self.root, self.data_list[idx][2])

        def __getitem__(self, idx: int) -> dict[str, Any]:
            sample = super().__getitem__(idx)
            if not self.midas_targets:
                return sample
            grid = sample.pop(GRID_KEY)
            disp_hw = tuple(int(s) for s in np.shape(sample["disp"])[-2:])
            top, left, h, w = grid_window(grid, disp_hw)  # type: ignore[arg-type]
            path = self.midas_cache_file(idx)
            shape = read_target_shape(path)
            if shape[2:] != self.transform.size:
                raise CacheFileError(
                    f"{path}: expected a target of the image size {self.transform.size}, got {shape[2:]}"
                )
            target = load_target(path, crop=(top, left, h, w))
            if self.midas.num_slots is not None:
                target = pad_slots(target, self.midas.num_slots)
            sample[TARGET_KEY] = target
            return sample

    MidasSceneFlowDataset.__name__ = MidasSceneFlowDataset.__qualname__ = base.__name__
    return MidasSceneFlowDataset


def pad_collate(collate: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap OpenStereo's collate function: pad the samples' targets with empty slots to the
    batch's largest K first (other samples pass unchanged).

    Shape:
        - each target: (K_i, 3, H, W); collated: (B, max K_i, 3, H, W)
    """

    def midas_collate(data_list: list[Any], *args: Any, **kwargs: Any) -> Any:
        if data_list and isinstance(data_list[0], Mapping) and TARGET_KEY in data_list[0]:
            k = max(int(s[TARGET_KEY].shape[0]) for s in data_list)
            data_list = [{**s, TARGET_KEY: pad_slots(s[TARGET_KEY], k)} for s in data_list]
        return collate(data_list, *args, **kwargs)

    midas_collate.__wrapped__ = collate  # type: ignore[attr-defined]
    return midas_collate
