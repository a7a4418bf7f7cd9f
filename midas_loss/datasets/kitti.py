"""KITTI 2015 and KITTI 2012 stereo training sets, in the layouts the benchmarks distribute.

KITTI 2015 (``data_scene_flow.zip``)::

    <root>/training/image_2/000000_10.png     left
    <root>/training/image_3/000000_10.png     right
    <root>/training/disp_occ_0/000000_10.png  ground truth, all pixels ("occ")
    <root>/training/disp_noc_0/000000_10.png  ground truth, non-occluded pixels ("noc")

KITTI 2012 (``data_stereo_flow.zip``)::

    <root>/training/colored_0/000000_10.png   left
    <root>/training/colored_1/000000_10.png   right
    <root>/training/disp_occ/000000_10.png
    <root>/training/disp_noc/000000_10.png

``root`` may also be the ``training`` folder itself. Only the ``*_10.png`` frames have ground
truth; they are the pairs read. Disparities are 16-bit PNGs storing ``256 * d``, 0 = no ground
truth (read by :func:`midas_loss.io.read_kitti_disparity`). The default region is ``"occ"``
(every pixel with ground truth), what the MIDAS authors' evaluator uses on KITTI; the ``noc``
region reads the ``disp_noc`` maps instead. Bad-pixel threshold 3 px; D1 is reported too.
"""

from __future__ import annotations

import os
from typing import ClassVar

import numpy as np

from ..io.images import read_kitti_disparity
from ._base import Region, StereoBenchmark, _Files, require_dir, require_file

__all__ = ["KITTI2012", "KITTI2015"]


class _KITTI(StereoBenchmark):
    left_dir: ClassVar[str] = ""
    right_dir: ClassVar[str] = ""
    occ_dir: ClassVar[str] = ""
    noc_dir: ClassVar[str] = ""
    threshold = 3.0
    default_region: ClassVar[Region] = "occ"
    reports_d1 = True

    def _training(self) -> str:
        nested = os.path.join(self.root, "training")
        if os.path.isdir(nested):
            return nested
        if os.path.isdir(os.path.join(self.root, self.left_dir)):
            return self.root  # root is the training folder itself
        return require_dir(self.name, nested, "'training'", self.root)

    def _scan(self) -> list[_Files]:
        base = self._training()
        disp_dir = self.occ_dir if self.region == "occ" else self.noc_dir
        dirs = {}
        for what, sub in (
            ("left image", self.left_dir),
            ("right image", self.right_dir),
            (f"{self.region} disparity", disp_dir),
        ):
            dirs[what] = require_dir(
                self.name, os.path.join(base, sub), f"{what} {sub!r}", self.root
            )
        names = sorted(n for n in os.listdir(dirs["left image"]) if n.endswith("_10.png"))
        out = []
        for n in names:
            stem = n[: -len(".png")]
            left = os.path.join(dirs["left image"], n)
            right = require_file(
                self.name, os.path.join(dirs["right image"], n), "right image", stem
            )
            disp = require_file(
                self.name,
                os.path.join(dirs[f"{self.region} disparity"], n),
                f"{self.region} disparity",
                stem,
            )
            out.append(_Files(stem, left, right, disp, None))
        return out

    def _disparity(self, files: _Files) -> np.ndarray:
        return read_kitti_disparity(files.disp)


class KITTI2015(_KITTI):
    """KITTI 2015 stereo training set (200 pairs); see the module docstring for the layout.

    Args:
        root: The folder holding ``training/``; default ``$MIDAS_KITTI2015``.
        region: ``"occ"`` (default, ``disp_occ_0``) or ``"noc"`` (``disp_noc_0``).
    """

    name = "kitti2015"
    env_var = "MIDAS_KITTI2015"
    left_dir = "image_2"
    right_dir = "image_3"
    occ_dir = "disp_occ_0"
    noc_dir = "disp_noc_0"


class KITTI2012(_KITTI):
    """KITTI 2012 stereo training set (194 pairs); see the module docstring for the layout.

    Args:
        root: The folder holding ``training/``; default ``$MIDAS_KITTI2012``.
        region: ``"occ"`` (default, ``disp_occ``) or ``"noc"`` (``disp_noc``).
    """

    name = "kitti2012"
    env_var = "MIDAS_KITTI2012"
    left_dir = "colored_0"
    right_dir = "colored_1"
    occ_dir = "disp_occ"
    noc_dir = "disp_noc"
