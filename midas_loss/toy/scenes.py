"""Datasets of procedural stereo scenes: a ``Dataset`` over seeds and a writer of PNG + PFM
datasets with a file list.

The scenes themselves: :mod:`~midas_loss.toy.geometry` (description),
:mod:`~midas_loss.toy.rendering` (ray casting), :mod:`~midas_loss.toy.sampling` (random scenes).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from ..core.checks import check_number
from ..core.progress import Progress
from .geometry import SceneConfig, ToyPair
from .sampling import make_pair

__all__ = ["ToyStereoDataset", "write_toy_dataset"]


def _check_seeds(seeds: int | Sequence[int]) -> Sequence[int]:
    if isinstance(seeds, bool):
        raise TypeError("seeds: expected an int or a sequence of ints, got bool")
    if isinstance(seeds, (int, np.integer)):
        check_number("seeds", int(seeds), minimum=0, integer=True)
        return range(int(seeds))
    if not isinstance(seeds, Sequence) or isinstance(seeds, str):
        raise TypeError(f"seeds: expected an int or a sequence of ints, got {type(seeds).__name__}")
    for i, s in enumerate(seeds):
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"seeds[{i}]: expected a non-negative int, got {s!r}")
    return seeds


class ToyStereoDataset(Dataset[ToyPair]):
    """A map-style dataset of procedural stereo pairs, one per seed (rendered on access).

    Args:
        seeds: The seeds of the items, or an int ``N`` for seeds ``0 .. N-1``.
        config: The scene distribution (default :class:`SceneConfig`).
        occlusion: Compute occlusion masks (else all False).

    Shape:
        - items: :class:`ToyPair` of (3, H, W), (3, H, W), (H, W), (H, W); the default
          ``DataLoader`` collation stacks them to a batch ToyPair with a leading B.
    """

    def __init__(
        self,
        seeds: int | Sequence[int],
        config: SceneConfig | None = None,
        *,
        occlusion: bool = True,
    ) -> None:
        self.seeds = _check_seeds(seeds)
        self.config = SceneConfig() if config is None else config
        if not isinstance(self.config, SceneConfig):
            raise TypeError(f"config: expected a SceneConfig, got {type(self.config).__name__}")
        self.occlusion = bool(occlusion)

    def __len__(self) -> int:
        return len(self.seeds)

    def __getitem__(self, index: int) -> ToyPair:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected 0 <= index < {len(self)}, got {index}")
        return make_pair(int(self.seeds[index]), self.config, occlusion=self.occlusion)


def _save_png(path: str, array: np.ndarray) -> None:
    try:
        from PIL import Image
    except ImportError as e:
        raise ImportError(
            "writing PNG files needs Pillow: pip install 'midas-loss[demo]' (or pip install pillow)"
        ) from e
    Image.fromarray(array).save(path)


def write_toy_dataset(
    root: str | os.PathLike[str],
    seeds: int | Sequence[int],
    config: SceneConfig | None = None,
    *,
    list_name: str = "toy.txt",
    occlusion: bool = True,
    progress: bool = False,
) -> Path:
    """Render pairs and write them to disk as a stereo dataset with a file list.

    Layout under ``root`` (``NNNNNN`` = the zero-padded seed)::

        left/NNNNNN.png    right/NNNNNN.png    (8-bit RGB)
        disp/NNNNNN.pfm    (float32 left disparity, image row order; see midas_loss.io.pfm)
        occ/NNNNNN.png     (8-bit, 255 = occluded; only with occlusion=True)
        <list_name>        (lines "left/NNNNNN.png right/NNNNNN.png disp/NNNNNN.pfm")

    The list is in the format of :func:`midas_loss.io.filelist.read_filelist` (paths relative
    to ``root``), so ``midas-loss generate --root ROOT --list ROOT/<list_name>`` reads it.

    Args:
        root: Output folder (created; existing files are overwritten).
        seeds: Seeds of the pairs, or an int ``N`` for seeds ``0 .. N-1``.
        config: The scene distribution (default :class:`SceneConfig`).
        list_name: File name of the list, written in ``root``.
        occlusion: Also write the occlusion masks.
        progress: Show a progress bar (if tqdm is installed).

    Returns:
        The path of the file list.
    """
    from ..io.filelist import StereoSample, write_filelist
    from ..io.pfm import write_pfm

    seed_list = _check_seeds(seeds)
    cfg = SceneConfig() if config is None else config
    if not isinstance(cfg, SceneConfig):
        raise TypeError(f"config: expected a SceneConfig, got {type(cfg).__name__}")
    if not isinstance(list_name, str) or not list_name or os.sep in list_name:
        raise ValueError(f"list_name: expected a plain file name, got {list_name!r}")
    out = Path(root)
    subdirs = ["left", "right", "disp"] + (["occ"] if occlusion else [])
    for sub in subdirs:
        (out / sub).mkdir(parents=True, exist_ok=True)
    bar = Progress(len(seed_list), "toy scenes", unit="pair", enabled=progress)
    samples: list[StereoSample] = []
    for seed in bar.iterate(seed_list):
        pair = make_pair(int(seed), cfg, occlusion=occlusion)
        stem = f"{int(seed):06d}"
        for view, img in (("left", pair.left), ("right", pair.right)):
            u8 = (img.permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
            _save_png(str(out / view / f"{stem}.png"), u8)
        write_pfm(out / "disp" / f"{stem}.pfm", pair.disparity.numpy())
        if occlusion:
            _save_png(
                str(out / "occ" / f"{stem}.png"), pair.occlusion.numpy().astype(np.uint8) * 255
            )
        samples.append(StereoSample(f"left/{stem}.png", f"right/{stem}.png", f"disp/{stem}.pfm"))
    list_path = out / list_name
    write_filelist(list_path, samples)
    return list_path
