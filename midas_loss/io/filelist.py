"""Stereo file lists in the style of the SceneFlow lists the upstream repositories use.

One sample per line, whitespace separated: ``left right [disparity]``, paths relative to a
root folder (absolute paths are kept as they are). Blank lines and lines starting with ``#``
are skipped. Paths therefore cannot contain whitespace.
"""

from __future__ import annotations

import os
from pathlib import PurePath
from typing import NamedTuple

__all__ = ["StereoSample", "cache_path_for", "read_filelist", "write_filelist"]


class StereoSample(NamedTuple):
    """One line of a file list.

    Attributes:
        left: Left image path as written in the list.
        right: Right image path as written in the list.
        disparity: Disparity path as written in the list, or ``None`` for a two-column line.
        root: The root the relative paths are joined to (``""`` for none).
    """

    left: str
    right: str
    disparity: str | None
    root: str = ""

    def resolve(self, name: str) -> str:
        """Full path of ``"left"``, ``"right"`` or ``"disparity"`` (joined to ``root``)."""
        rel = getattr(self, name)
        if rel is None:
            raise ValueError(f"{name}: this sample has no {name} path (two-column file list line)")
        return os.path.join(self.root, rel) if self.root else rel


def read_filelist(
    path: str | os.PathLike[str],
    root: str | os.PathLike[str] = "",
    *,
    require_disparity: bool = False,
) -> list[StereoSample]:
    """Read a stereo file list.

    Args:
        path: The list file.
        root: Folder the relative paths in the list are relative to.
        require_disparity: Reject two-column lines (generation needs the label).

    Returns:
        The samples in file order.

    Raises:
        ValueError: A line with a number of fields other than 2 or 3 (or 2 when
            ``require_disparity``), naming the file and line number.
    """
    p = os.fspath(path)
    root_s = os.fspath(root)
    samples: list[StereoSample] = []
    with open(p, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = text.split()
            allowed = (3,) if require_disparity else (2, 3)
            if len(fields) not in allowed:
                want = (
                    "3 fields (left right disparity)"
                    if require_disparity
                    else "2 or 3 fields (left right [disparity])"
                )
                raise ValueError(f"{p}:{lineno}: expected {want}, got {len(fields)}: {text!r}")
            disp = fields[2] if len(fields) == 3 else None
            samples.append(StereoSample(fields[0], fields[1], disp, root_s))
    return samples


def write_filelist(
    path: str | os.PathLike[str], samples: list[StereoSample] | list[tuple[str, ...]]
) -> None:
    """Write samples as a file list (one ``left right [disparity]`` line each)."""
    with open(os.fspath(path), "w", encoding="utf-8") as f:
        for s in samples:
            fields = [x for x in tuple(s)[:3] if x]
            for x in fields:
                if any(c.isspace() for c in x):
                    raise ValueError(
                        f"samples: path {x!r} contains whitespace, which file lists cannot hold"
                    )
            f.write(" ".join(fields) + "\n")


def cache_path_for(out: str | os.PathLike[str], disparity: str, suffix: str) -> str:
    """Path of the cache file of a sample: its disparity path, mirrored under ``out``, with the
    extension replaced by ``suffix`` (e.g. ``.npz``).

    Absolute disparity paths lose their anchor (``/`` or the drive), so they mirror under
    ``out`` too; ``..`` components are refused (they would escape ``out``).
    """
    pp = PurePath(disparity)
    parts = pp.parts[1:] if pp.anchor else pp.parts
    if any(part == ".." for part in parts):
        raise ValueError(
            f"disparity: path {disparity!r} contains '..', which would leave the cache folder"
        )
    if not parts:
        raise ValueError(f"disparity: expected a file path, got {disparity!r}")
    rel = PurePath(*parts)
    return os.path.join(os.fspath(out), str(rel.with_suffix(suffix)))
