"""PFM reader/writer: files written here, both byte orders, the scale sign, bad files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss.io import read_pfm, read_pfm_header, write_pfm


def hand_written_pfm(
    path: Path, rows: list[list[float]], byteorder: str, scale: float = 1.0
) -> None:
    """A PFM written from the format description: header, then rows bottom-first."""
    h, w = len(rows), len(rows[0])
    fmt = "<" if byteorder == "little" else ">"
    s = -scale if byteorder == "little" else scale
    body = b"".join(struct.pack(fmt + "f" * w, *row) for row in reversed(rows))
    path.write_bytes(f"Pf\n{w} {h}\n{s}\n".encode() + body)


@pytest.mark.parametrize("byteorder", ["little", "big"])
def test_reads_hand_written_file(tmp_path: Path, byteorder: str) -> None:
    rows = [[1.0, 2.5, -3.0], [4.0, 5.0, float("inf")]]
    hand_written_pfm(tmp_path / "a.pfm", rows, byteorder, scale=2.0)
    a = read_pfm(tmp_path / "a.pfm")
    assert a.dtype == np.float32 and a.shape == (2, 3) and a.flags.c_contiguous
    np.testing.assert_array_equal(a, np.array(rows, dtype=np.float32))  # top row first
    h = read_pfm_header(tmp_path / "a.pfm")
    assert (h.width, h.height, h.channels, h.scale, h.byteorder) == (3, 2, 1, 2.0, byteorder)


@pytest.mark.parametrize("byteorder", ["little", "big"])
def test_writer_scale_sign_and_byte_order(tmp_path: Path, byteorder: str) -> None:
    a = np.arange(6, dtype=np.float32).reshape(2, 3) + 0.25
    write_pfm(tmp_path / "b.pfm", a, byteorder=byteorder, scale=1.5)
    raw = (tmp_path / "b.pfm").read_bytes()
    lines = raw.split(b"\n", 3)
    assert lines[0] == b"Pf" and lines[1] == b"3 2"
    assert float(lines[2]) == (-1.5 if byteorder == "little" else 1.5)
    fmt = "<" if byteorder == "little" else ">"
    # first stored row is the bottom image row
    assert struct.unpack(fmt + "3f", lines[3][:12]) == tuple(a[1].tolist())
    np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), a)


def test_three_channels_and_one_line_header(tmp_path: Path) -> None:
    a = np.random.default_rng(0).standard_normal((4, 5, 3)).astype(np.float32)
    write_pfm(tmp_path / "c.pfm", a, byteorder="big")
    np.testing.assert_array_equal(read_pfm(tmp_path / "c.pfm"), a)
    body = np.ascontiguousarray(a[::-1], dtype="<f4").tobytes()
    (tmp_path / "d.pfm").write_bytes(b"PF 5 4 -1.0\n" + body)  # header tokens on one line
    np.testing.assert_array_equal(read_pfm(tmp_path / "d.pfm"), a)


@given(
    h=st.integers(1, 6),
    w=st.integers(1, 6),
    big=st.booleans(),
    data=st.data(),
)
@settings(max_examples=25, deadline=None)
def test_round_trip_property(
    tmp_path_factory: pytest.TempPathFactory, h: int, w: int, big: bool, data: st.DataObject
) -> None:
    vals = data.draw(st.lists(st.floats(width=32, allow_nan=False), min_size=h * w, max_size=h * w))
    a = np.array(vals, dtype=np.float32).reshape(h, w)
    p = tmp_path_factory.mktemp("pfm") / "x.pfm"
    write_pfm(p, a, byteorder="big" if big else "little")
    np.testing.assert_array_equal(read_pfm(p), a)


def test_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "e.pfm"
    write_pfm(p, np.ones((3, 4), np.float32))
    raw = p.read_bytes()
    p.write_bytes(raw[:-5])
    with pytest.raises(
        ValueError, match=r"e\.pfm: truncated PFM file \(expected 48 data bytes.*got 43"
    ):
        read_pfm(p)
    p.write_bytes(b"P6\n4 3\n255\n")
    with pytest.raises(ValueError, match="not a PFM file"):
        read_pfm(p)
    p.write_bytes(b"Pf\nfour 3\n-1\n")
    with pytest.raises(ValueError, match="width/height are not integers"):
        read_pfm(p)
    p.write_bytes(b"Pf\n4 3\n0\n" + b"\0" * 48)
    with pytest.raises(ValueError, match="non-zero scale"):
        read_pfm(p)
    p.write_bytes(b"Pf\n4")
    with pytest.raises(ValueError, match="truncated"):
        read_pfm(p)


def test_writer_validates(tmp_path: Path) -> None:
    with pytest.raises(
        ValueError, match=r"array: expected shape \(H, W\) or \(H, W, 3\), got \(2, 2, 2\)"
    ):
        write_pfm(tmp_path / "f.pfm", np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="scale"):
        write_pfm(tmp_path / "f.pfm", np.zeros((2, 2)), scale=-1.0)
    with pytest.raises(ValueError, match="byteorder"):
        write_pfm(tmp_path / "f.pfm", np.zeros((2, 2)), byteorder="middle")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="dtype"):
        write_pfm(tmp_path / "f.pfm", np.zeros((2, 2), dtype=complex))
