"""File lists and cache path mirroring."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from midas_loss.io import StereoSample, cache_path_for, read_filelist, write_filelist


def test_read_and_resolve(tmp_path: Path) -> None:
    f = tmp_path / "list.txt"
    f.write_text(
        "# comment\n\na/l.png a/r.png d/0.pfm\n  b/l.png\tb/r.png  \n/abs/l.png /abs/r.png /abs/d.pfm\n"
    )
    s = read_filelist(f, "/data")
    assert s == [
        StereoSample("a/l.png", "a/r.png", "d/0.pfm", "/data"),
        StereoSample("b/l.png", "b/r.png", None, "/data"),
        StereoSample("/abs/l.png", "/abs/r.png", "/abs/d.pfm", "/data"),
    ]
    assert s[0].resolve("left") == os.path.join("/data", "a/l.png")
    assert s[2].resolve("disparity") == "/abs/d.pfm"
    with pytest.raises(ValueError, match="no disparity"):
        s[1].resolve("disparity")
    assert read_filelist(f)[0].resolve("right") == "a/r.png"


def test_errors_name_file_and_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.txt"
    f.write_text("a b c\nonly_one\n")
    with pytest.raises(ValueError, match=r"bad\.txt:2: expected 2 or 3 fields.*got 1"):
        read_filelist(f)
    f.write_text("a b c\na b\n")
    with pytest.raises(ValueError, match=r"bad\.txt:2: expected 3 fields"):
        read_filelist(f, require_disparity=True)


def test_write_round_trip(tmp_path: Path) -> None:
    f = tmp_path / "w.txt"
    samples = [StereoSample("l.png", "r.png", "d.pfm"), StereoSample("l2.png", "r2.png", None)]
    write_filelist(f, samples)
    assert read_filelist(f) == samples
    with pytest.raises(ValueError, match="whitespace"):
        write_filelist(f, [("a b.png", "r.png", "d.pfm")])


def test_cache_path_mirrors_disparity() -> None:
    assert cache_path_for(
        "/out", "frames_disparity/TRAIN/A/0000/left/0006.pfm", ".npz"
    ) == os.path.join("/out", "frames_disparity/TRAIN/A/0000/left/0006.npz")
    assert cache_path_for("/out", "/abs/x/d.png", ".npz") == os.path.join("/out", "abs/x/d.npz")
    with pytest.raises(ValueError, match=r"'\.\.'"):
        cache_path_for("/out", "../escape.pfm", ".npz")
