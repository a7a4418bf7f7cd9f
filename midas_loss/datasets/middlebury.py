"""Middlebury 2014 stereo training set (MiddEval3), half resolution by default.

Layout of the official MiddEval3 archives (``MiddEval3-data-H.zip`` + ``MiddEval3-GT0-H.zip``,
15 training scenes)::

    <root>/trainingH/<Scene>/im0.png          left
    <root>/trainingH/<Scene>/im1.png          right
    <root>/trainingH/<Scene>/disp0GT.pfm      ground truth (inf = unknown)
    <root>/trainingH/<Scene>/mask0nocc.png    255 = non-occluded, 128 = occluded, 0 = unknown

``root`` may be the ``MiddEval3`` folder or the ``training<R>`` folder itself; a scene is a
sub-folder holding ``im0.png``. The paper evaluates the official half-resolution ("H") set at a
2 px threshold on the non-occluded pixels (``mask0nocc.png == 255``, the authors' evaluator);
``resolution="F"`` or ``"Q"`` reads ``trainingF``/``trainingQ`` instead.

Half resolution from full-resolution data (``half_from_full=True``, reading ``trainingF``):
the official H files are the reference and should be preferred; when only F is at hand, each
H pixel is made from the 2x2 block of F pixels it covers, by the rule of
:mod:`midas_loss.datasets.halving` (a trailing odd row/column is dropped):

* images: the block mean of each channel, rounded half up, ``(a + b + c + d + 2) // 4``
  (:func:`~midas_loss.datasets.halving.halve_block_mean`);
* disparity: the block mean divided by 2 when all four F disparities are valid (finite, > 0),
  otherwise invalid (:func:`~midas_loss.datasets.halving.halve_disparity`, computed in
  float64, no spread rule);
* non-occlusion mask: true only when all four F pixels are non-occluded (255).

This keeps only blocks that are entirely valid (conservative at depth edges), so its numbers
are close to, but not the same as, those on the official H files.
"""

from __future__ import annotations

import os
from typing import ClassVar, Literal

import numpy as np
import torch

from ..core.checks import check_choice
from ..io.pfm import read_pfm
from ._base import (
    EvalSample,
    Region,
    StereoBenchmark,
    _Files,
    finite_positive,
    require_file,
    scene_names,
)
from .halving import halve_block_mean, halve_disparity

__all__ = ["Middlebury", "Resolution"]

Resolution = Literal["F", "H", "Q"]

#: The four files of a scene folder: left, right, ground truth, non-occlusion mask.
SCENE_FILES = ("im0.png", "im1.png", "disp0GT.pfm", "mask0nocc.png")


def scan_scenes(dataset: str, folder: str, root: str, region: Region) -> list[_Files]:
    """The scenes of a Middlebury-style folder (one sub-folder with ``im0.png`` each)."""
    scenes = scene_names(
        folder,
        f"{dataset}: expected scene folders holding {', '.join(SCENE_FILES)} under "
        f"{folder!r}, found none (root {root!r})",
    )
    out = []
    for s in scenes:
        d = os.path.join(folder, s)
        left, right, gt, mask = (os.path.join(d, n) for n in SCENE_FILES)
        require_file(dataset, right, "right image", s)
        require_file(dataset, gt, "ground-truth disparity", s)
        if region == "noc":
            require_file(dataset, mask, "non-occlusion mask", s)
        out.append(_Files(s, left, right, gt, mask if region == "noc" else None))
    return out


def _halve_mask(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape[0] // 2 * 2, mask.shape[1] // 2 * 2
    m = mask[:h, :w]
    return m[0::2, 0::2] & m[1::2, 0::2] & m[0::2, 1::2] & m[1::2, 1::2]


class Middlebury(StereoBenchmark):
    """Middlebury 2014 training scenes (MiddEval3); see the module docstring for the layout.

    Args:
        root: The ``MiddEval3`` folder (or ``training<R>`` itself); default
            ``$MIDAS_MIDDLEBURY``.
        region: ``"noc"`` (default, ``mask0nocc.png == 255``) or ``"occ"`` (every pixel with
            finite ground truth).
        resolution: ``"H"`` (default, the paper's), ``"F"`` or ``"Q"``: reads
            ``training<resolution>``.
        half_from_full: Build the half-resolution pairs from ``trainingF`` (see the module
            docstring for the exact rule); needs ``resolution="H"``.
    """

    name = "middlebury"
    env_var = "MIDAS_MIDDLEBURY"
    threshold = 2.0
    default_region: ClassVar[Region] = "noc"

    def __init__(
        self,
        root: str | os.PathLike[str] | None = None,
        *,
        region: Region | None = None,
        resolution: Resolution = "H",
        half_from_full: bool = False,
    ) -> None:
        self.resolution = check_choice("resolution", resolution, ("F", "H", "Q"))
        if half_from_full and resolution != "H":
            raise ValueError(
                f"half_from_full: builds the half-resolution set, expected resolution='H', "
                f"got {resolution!r}"
            )
        self.half_from_full = bool(half_from_full)
        super().__init__(root, region=region)

    def _scan(self) -> list[_Files]:
        read = "F" if self.half_from_full else self.resolution
        sub = f"training{read}"
        if os.path.basename(os.path.normpath(self.root)) == sub:
            folder = self.root
        else:
            folder = os.path.join(self.root, sub)
            if not os.path.isdir(folder):
                hint = ""
                if read == "H" and os.path.isdir(os.path.join(self.root, "trainingF")):
                    hint = (
                        "; only 'trainingF' is there: pass half_from_full=True "
                        "(--middlebury-from-full) to halve it, or get the official H set"
                    )
                raise ValueError(
                    f"{self.name}: expected the folder {folder!r} (MiddEval3 layout "
                    f"training{read}/<Scene>/{{{', '.join(SCENE_FILES)}}}) under root "
                    f"{self.root!r}{hint}"
                )
        return scan_scenes(self.name, folder, self.root, self.region)

    def _disparity(self, files: _Files) -> np.ndarray:
        return read_pfm(files.disp)

    def __getitem__(self, index: int) -> EvalSample:
        s = super().__getitem__(index)
        if not self.half_from_full:
            return s
        disp = halve_disparity(torch.from_numpy(np.array(s.disp)), accumulate=torch.float64).numpy()
        valid = np.isfinite(disp)
        if self.region == "noc":
            # the full-resolution valid mask is (finite GT) & nocc; halve nocc alone
            nocc = _halve_mask(s.valid | ~np.isfinite(s.disp))
            valid &= nocc
        return EvalSample(
            s.name,
            halve_block_mean(s.left),
            halve_block_mean(s.right),
            finite_positive(disp),
            valid,
        )
