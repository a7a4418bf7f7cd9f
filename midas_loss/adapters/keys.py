"""One cache for one SceneFlow copy: layout-independent sample keys and the cache index.

``midas-loss generate`` writes each target to its disparity path as the file list spells it,
mirrored under the cache folder (:func:`~midas_loss.io.cache_path_for`). The three repositories
spell the same SceneFlow sample differently: PSMNet walks ``frames_cleanpass`` with
``frames_disparity``, ``monkaa_disparity`` and ``driving_disparity``; the GwcNet and PCWNet lists
use ``frames_finalpass`` with ``disparity/``, Monkaa and Driving moved into ``disparity/TRAIN``.
What names a sample in every layout is its path below the subset's folders: the scene folders,
the camera and the frame (:func:`sample_key`):

* FlyingThings3D: ``frames_disparity/TRAIN/A/0000/left/0006.pfm`` (PSMNet) and
  ``disparity/TRAIN/A/0000/left/0006.pfm`` (GwcNet, PCWNet): ``TRAIN/A/0000/left/0006``;
* Driving: ``driving_disparity/35mm_focallength/scene_backwards/fast/left/0001.pfm`` and
  ``disparity/TRAIN/35mm_focallength/scene_backwards/fast/left/0001.pfm``:
  ``35mm_focallength/scene_backwards/fast/left/0001``;
* Monkaa: ``monkaa_disparity/a_rain_of_stones_x2/left/0000.pfm`` and
  ``disparity/TRAIN/a_rain_of_stones_x2/left/0000.pfm``: ``a_rain_of_stones_x2/left/0000``.

A training sample's cache file is the file its own disparity path mirrors to when there is one,
else the one file of the cache with the same key (:func:`find_target`); a key that several files
share is an error, never a guess. Paths outside these patterns (KITTI, other data sets) have no
key and are found under their mirrored path only. The index of a cache folder (one walk of the
folder) is built once per process and kept; DataLoader workers forked after the start-up check
inherit it.
"""

from __future__ import annotations

import os
import re
import threading
from pathlib import PurePath

from ..io.cache import CACHE_SUFFIX, CacheFileError
from ..io.filelist import cache_path_for

__all__ = ["AmbiguousTargetError", "CacheIndex", "cache_index", "find_target", "relative_disparity", "sample_key", "target_file"]

class AmbiguousTargetError(CacheFileError):
    """Several files of a cache carry the sample key of a training sample (none mirrors its
    path): the cache was generated from two layouts or two copies; keep one file per sample."""


_FOCAL = re.compile(r"\d+mm_focallength")
_CAMERAS = ("left", "right")


def sample_key(path: str) -> str | None:
    """The layout-independent key of a SceneFlow disparity (or cache) path, None for others.

    Args:
        path: A disparity path (``.pfm``) or cache file path (``.npz``), relative or absolute.

    Returns:
        ``scene folders/camera/frame`` without the extension (see the module docstring), or
        None when the path is not a FlyingThings3D, Driving or Monkaa sample.
    """
    parts = PurePath(path).parts
    if len(parts) < 4 or parts[-2] not in _CAMERAS:
        return None
    scene = parts[:-2]
    tail = (parts[-2], PurePath(parts[-1]).stem)
    if len(scene) >= 3 and (
        (scene[-3] in ("TRAIN", "TEST") and scene[-2] in ("A", "B", "C") and scene[-1].isdigit())
        or (
            _FOCAL.fullmatch(scene[-3]) is not None
            and scene[-2] in ("scene_backwards", "scene_forwards")
            and scene[-1] in ("fast", "slow")
        )
    ):
        return "/".join((*scene[-3:], *tail))  # FlyingThings3D or Driving: three scene folders
    if any("disparity" in p.lower() for p in scene[:-1]):
        return "/".join((scene[-1], *tail))  # Monkaa: the scene folder under a disparity folder
    return None


def relative_disparity(disp_path: str, root: str = "") -> str:
    """``disp_path`` relative to ``root`` when it lies below it (PSMNet's paths carry the
    ``--datapath`` prefix), else as given."""
    if root:
        r, d = os.path.abspath(root), os.path.abspath(disp_path)
        if os.path.commonpath([r, d]) == r:
            return os.path.relpath(d, r)
    return disp_path


def target_file(cache: str | os.PathLike[str], disp_path: str, root: str = "") -> str:
    """Where ``midas-loss generate --root ROOT --out CACHE`` writes the target of ``disp_path``:
    the path relative to ``root`` (the file list's root, the ``--datapath``), mirrored under
    ``cache`` with the ``.npz`` suffix."""
    return cache_path_for(cache, relative_disparity(disp_path, root), CACHE_SUFFIX)


class CacheIndex:
    """The ``.npz`` files below a cache folder by :func:`sample_key`.

    Args:
        cache: The cache folder (one walk; temporaries ``.<name>.tmp`` are skipped).

    Attributes:
        folder: The folder, absolute.
        by_key: Key -> the files (absolute paths) that carry it.
        count: Number of cache files found.
    """

    def __init__(self, cache: str | os.PathLike[str]) -> None:
        self.folder = os.path.abspath(os.fspath(cache))
        self.by_key: dict[str, list[str]] = {}
        self.count = 0
        for top, dirs, files in os.walk(self.folder):
            dirs.sort()
            for f in sorted(files):
                if f.endswith(CACHE_SUFFIX) and not f.startswith("."):
                    self.count += 1
                    full = os.path.join(top, f)
                    key = sample_key(os.path.relpath(full, self.folder))
                    if key is not None:
                        self.by_key.setdefault(key, []).append(full)

    def candidates(self, disp_path: str) -> list[str]:
        """The files of ``disp_path``'s key (none for a path without a key)."""
        key = sample_key(disp_path)
        return list(self.by_key.get(key, ())) if key is not None else []


_INDEXES: dict[str, CacheIndex] = {}
_LOCK = threading.Lock()


def cache_index(cache: str | os.PathLike[str], *, refresh: bool = False) -> CacheIndex:
    """The :class:`CacheIndex` of ``cache``, built on first use in this process (or again with
    ``refresh``)."""
    folder = os.path.abspath(os.fspath(cache))
    with _LOCK:
        if refresh or folder not in _INDEXES:
            _INDEXES[folder] = CacheIndex(folder)
        return _INDEXES[folder]


def find_target(cache: str | os.PathLike[str], disp_path: str, root: str = "") -> str:
    """The cache file of a training sample, whatever layout generated the cache.

    Args:
        cache: The cache folder (``--midas-cache``).
        disp_path: The sample's disparity path as the repository's loader has it.
        root: The root its relative form is taken against (PSMNet's ``--datapath``).

    Returns:
        :func:`target_file` when that file exists, else the one file with the same
        :func:`sample_key`.

    Raises:
        CacheFileError: No such file.
        AmbiguousTargetError: Several files share the key (all named).
    """
    mirrored = target_file(cache, disp_path, root)
    if os.path.isfile(mirrored):
        return mirrored
    rel = relative_disparity(disp_path, root)
    found = cache_index(cache).candidates(rel)
    if len(found) == 1:
        return found[0]
    key = sample_key(rel)
    if found:
        raise AmbiguousTargetError(
            f"{mirrored}: no such cache file, and {len(found)} files of the cache carry the "
            f"sample key {key!r} of {disp_path}: {', '.join(found)}; keep one of them"
        )
    what = f" nor any file with its sample key {key!r}" if key is not None else ""
    raise CacheFileError(
        f"{mirrored}: no such cache file{what} for the training sample {disp_path} "
        f"(run `midas-loss generate --out {os.fspath(cache)}` over a list holding it)"
    )
