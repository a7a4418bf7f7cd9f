"""Shared machinery of the benchmark readers: root resolution, file checks, the sample type."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import ClassVar, Literal, NamedTuple, get_args

import numpy as np
import torch

from ..core.checks import check_choice
from ..io.images import read_image

__all__: list[str] = []  # private module

Region = Literal["occ", "noc"]
REGIONS: tuple[str, ...] = get_args(Region)


class EvalSample(NamedTuple):
    """One evaluation pair of a benchmark.

    Attributes:
        name: The pair's name (file stem or scene folder), unique within the data set.
        left: Left image, 8-bit RGB (grey images repeated to 3 channels).
        right: Right image, 8-bit RGB.
        disp: Ground-truth disparity in pixels, float32; NaN where there is none.
        valid: Boolean mask of the pixels to evaluate: ground truth present and, for the
            ``"noc"`` region, not occluded.

    Shape:
        - left, right: (H, W, 3)
        - disp, valid: (H, W)
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray
    valid: np.ndarray


class _Files(NamedTuple):
    name: str
    left: str
    right: str
    disp: str
    mask: str | None  # non-occlusion mask file, when the region needs one


def resolve_root(
    dataset: str, root: str | os.PathLike[str] | None, env_var: str, option: str
) -> str:
    """The data set's root folder from ``root`` or the environment variable ``env_var``."""
    source = "root="
    if root is None:
        value = os.environ.get(env_var, "")
        if not value:
            raise ValueError(
                f"{dataset}: no root folder given; pass root= ({option} on the command line) "
                f"or set the environment variable {env_var}"
            )
        root, source = value, f"the environment variable {env_var}"
    path = os.path.abspath(os.path.expanduser(os.fspath(root)))
    if not os.path.isdir(path):
        raise ValueError(f"{dataset}: root folder {path!r} (from {source}) does not exist")
    return path


def require_dir(dataset: str, path: str, what: str, root: str) -> str:
    """``path`` if it is a folder, else an error saying what was expected where."""
    if not os.path.isdir(path):
        raise ValueError(
            f"{dataset}: expected the {what} folder {path!r} under root {root!r}; "
            "is the root the folder the benchmark's archive was extracted to?"
        )
    return path


def require_file(dataset: str, path: str, what: str, pair: str) -> str:
    """``path`` if it is a file, else an error naming the missing file and its pair."""
    if not os.path.isfile(path):
        raise ValueError(f"{dataset}: expected the {what} file {path!r} for pair {pair!r}")
    return path


def scene_names(folder: str, missing: str) -> list[str]:
    """The sub-folders of ``folder`` holding an ``im0.png`` (Middlebury/ETH3D scenes), sorted;
    if there are none, a ``ValueError`` with the caller's message ``missing``."""
    scenes = sorted(s for s in os.listdir(folder) if os.path.isfile(os.path.join(folder, s, "im0.png")))
    if not scenes:
        raise ValueError(missing)
    return scenes


def read_mask255(path: str) -> np.ndarray:
    """A mask PNG (Middlebury/ETH3D ``mask0nocc.png``): true where the value is 255."""
    from PIL import Image  # pillow is needed for every PNG here

    with Image.open(path) as im:
        return np.asarray(im.convert("L"), dtype=np.uint8) == 255


def finite_positive(disp: np.ndarray) -> np.ndarray:
    """``disp`` with every non-finite or non-positive value replaced by NaN (float32)."""
    d = np.ascontiguousarray(disp, dtype=np.float32)
    bad = ~(np.isfinite(d) & (d > 0))
    if bad.any():
        d = d.copy()
        d[bad] = np.nan
    return d


def check_sizes(dataset: str, files: _Files, arrays: Sequence[tuple[str, np.ndarray]]) -> None:
    """All arrays of a pair share one (H, W); the error names the files."""
    ref_name, ref = arrays[0]
    for what, a in arrays[1:]:
        if a.shape[:2] != ref.shape[:2]:
            raise ValueError(
                f"{dataset}: pair {files.name!r}: {what} has size {a.shape[:2]}, expected the "
                f"{ref_name} size {ref.shape[:2]} (files {files.left!r}, {files.disp!r})"
            )


class StereoBenchmark(torch.utils.data.Dataset):
    """Base class of the benchmark readers (a map-style dataset of :class:`EvalSample`).

    Subclasses set the class attributes and implement ``_scan`` (the file names, checked at
    construction so that a malformed folder fails before any network runs) and ``_disparity``.

    Args:
        root: The benchmark's folder; default the environment variable ``env_var``.
        region: ``"occ"`` (every pixel with ground truth), ``"noc"`` (non-occluded pixels
            only) or ``None`` for ``default_region`` (the choice of the authors' evaluator).
    """

    #: Registry name.
    name: ClassVar[str] = ""
    #: Environment variable holding the default root.
    env_var: ClassVar[str] = ""
    #: Bad-pixel threshold of the paper's protocol, in pixels.
    threshold: ClassVar[float] = 3.0
    #: Region evaluated by default (that of the authors' evaluator).
    default_region: ClassVar[Region] = "occ"
    #: Whether KITTI's D1 is reported.
    reports_d1: ClassVar[bool] = False

    def __init__(
        self, root: str | os.PathLike[str] | None = None, *, region: Region | None = None
    ) -> None:
        self.region: Region = (
            self.default_region if region is None else check_choice("region", region, REGIONS)  # type: ignore[assignment]
        )
        option = f"--{self.name}-root"
        self.root = resolve_root(self.name, root, self.env_var, option)
        self.files: list[_Files] = self._scan()
        if not self.files:
            raise ValueError(f"{self.name}: found no stereo pairs under {self.root!r}")

    def _scan(self) -> list[_Files]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _disparity(self, files: _Files) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> EvalSample:
        f = self.files[index]
        left = read_image(f.left)
        right = read_image(f.right)
        disp = finite_positive(self._disparity(f))
        valid = np.isfinite(disp)
        arrays = [("left image", left), ("right image", right), ("disparity", disp)]
        if f.mask is not None:
            mask = read_mask255(f.mask)
            arrays.append(("non-occlusion mask", mask))
            check_sizes(self.name, f, arrays)
            valid &= mask
        else:
            check_sizes(self.name, f, arrays)
        return EvalSample(f.name, left, right, disp, valid)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={self.root!r}, region={self.region!r}, pairs={len(self)})"
        )
