"""ETH3D low-resolution two-view stereo training set (27 scenes).

The benchmark distributes images and ground truth in two archives
(``two_view_training.7z``, ``two_view_training_gt.7z``) that extract to folders of the same
scene names::

    <root>/two_view_training/<scene>/im0.png, im1.png        (grey images)
    <root>/two_view_training_gt/<scene>/disp0GT.pfm          (inf = unknown)
    <root>/two_view_training_gt/<scene>/mask0nocc.png        (255 = non-occluded)

Both archives extracted into one folder (``<root>/<scene>/{im0.png, im1.png, disp0GT.pfm,
mask0nocc.png}``, the layout of the MIDAS authors' file lists) is read too, and ``gt_root``
points at a ground-truth folder elsewhere. Grey images are given as 3 equal channels (what the
networks expect). The default region is ``"noc"`` (``mask0nocc.png == 255``, the authors'
evaluator); bad-pixel threshold 1 px.
"""

from __future__ import annotations

import os
from typing import ClassVar

import numpy as np

from ..io.pfm import read_pfm
from ._base import (
    Region,
    StereoBenchmark,
    _Files,
    require_dir,
    require_file,
    resolve_root,
    scene_names,
)

__all__ = ["ETH3D"]


class ETH3D(StereoBenchmark):
    """ETH3D two-view training scenes; see the module docstring for the layouts.

    Args:
        root: The folder holding ``two_view_training/`` (or the scene folders); default
            ``$MIDAS_ETH3D``.
        region: ``"noc"`` (default) or ``"occ"`` (every pixel with finite ground truth).
        gt_root: Folder of the ground-truth scene folders; default
            ``<root>/two_view_training_gt`` when it exists, else the scene folders themselves.
    """

    name = "eth3d"
    env_var = "MIDAS_ETH3D"
    threshold = 1.0
    default_region: ClassVar[Region] = "noc"

    def __init__(
        self,
        root: str | os.PathLike[str] | None = None,
        *,
        region: Region | None = None,
        gt_root: str | os.PathLike[str] | None = None,
    ) -> None:
        self.gt_root = None if gt_root is None else os.fspath(gt_root)
        super().__init__(root, region=region)

    def _scan(self) -> list[_Files]:
        nested = os.path.join(self.root, "two_view_training")
        images = nested if os.path.isdir(nested) else self.root
        if self.gt_root is not None:
            gt = resolve_root(self.name, self.gt_root, self.env_var, "--eth3d-gt-root")
        elif os.path.isdir(os.path.join(self.root, "two_view_training_gt")):
            gt = os.path.join(self.root, "two_view_training_gt")
        else:
            gt = images
        scenes = scene_names(
            images,
            f"{self.name}: expected scene folders holding im0.png, im1.png under "
            f"{images!r} (root {self.root!r}; the 'two_view_training' archive), found none",
        )
        out = []
        for s in scenes:
            d = os.path.join(images, s)
            require_file(self.name, os.path.join(d, "im1.png"), "right image", s)
            g = require_dir(self.name, os.path.join(gt, s), f"ground-truth scene {s!r}", gt)
            disp = os.path.join(g, "disp0GT.pfm")
            if not os.path.isfile(disp):
                raise ValueError(
                    f"{self.name}: expected the ground-truth disparity file {disp!r} for pair "
                    f"{s!r} (from the two_view_training_gt archive: extract it next to the "
                    "images, into <root>/two_view_training_gt, or pass gt_root= / --eth3d-gt-root)"
                )
            mask = None
            if self.region == "noc":
                mask = require_file(
                    self.name, os.path.join(g, "mask0nocc.png"), "non-occlusion mask", s
                )
            out.append(
                _Files(s, os.path.join(d, "im0.png"), os.path.join(d, "im1.png"), disp, mask)
            )
        return out

    def _disparity(self, files: _Files) -> np.ndarray:
        return read_pfm(files.disp)
