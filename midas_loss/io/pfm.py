"""Portable Float Map (PFM) reading and writing.

PFM is the format of the SceneFlow (and Middlebury) disparity maps. A file is a text header
followed by raw 32-bit floats::

    Pf            (one channel; "PF" for three)
    W H
    S             (scale; its sign gives the byte order: negative = little-endian)
    <W * H * C floats, bottom row first>

:func:`read_pfm` returns the rows top-first (image order); :func:`write_pfm` takes them in
image order and writes them bottom-first, as the format wants. Header tokens may be separated by
any whitespace (some writers put the three on one line); exactly one whitespace character
follows the scale. A file shorter than its header announces is reported as truncated.
"""

from __future__ import annotations

import os
from typing import BinaryIO, Literal, NamedTuple

import numpy as np

__all__ = ["PFMHeader", "read_pfm", "read_pfm_header", "write_pfm"]

ByteOrder = Literal["little", "big"]


class PFMHeader(NamedTuple):
    """Header of a PFM file.

    Attributes:
        width: Columns.
        height: Rows.
        channels: 1 (``Pf``) or 3 (``PF``).
        scale: The absolute value of the scale field.
        byteorder: ``"little"`` (negative scale field) or ``"big"`` (positive).
        data_offset: Byte offset of the first float.
    """

    width: int
    height: int
    channels: int
    scale: float
    byteorder: ByteOrder
    data_offset: int


_WHITESPACE = b" \t\r\n"


def _token(f: BinaryIO, path: str, what: str) -> bytes:
    """Next whitespace-separated token; leaves the stream just after its terminating byte."""
    c = f.read(1)
    while c and c in _WHITESPACE:
        c = f.read(1)
    out = b""
    while c and c not in _WHITESPACE:
        out += c
        if len(out) > 64:
            raise ValueError(f"{path}: malformed PFM header (field {what} is too long)")
        c = f.read(1)
    if not out:
        raise ValueError(f"{path}: malformed PFM header (missing {what})")
    if not c:
        raise ValueError(f"{path}: truncated PFM file (header ends after {what})")
    return out


def _parse_header(f: BinaryIO, path: str) -> PFMHeader:
    magic = _token(f, path, "the magic 'Pf'/'PF'")
    if magic not in (b"Pf", b"PF"):
        raise ValueError(f"{path}: not a PFM file (expected magic 'Pf' or 'PF', got {magic[:8]!r})")
    channels = 3 if magic == b"PF" else 1
    try:
        width = int(_token(f, path, "the width"))
        height = int(_token(f, path, "the height"))
    except ValueError as e:
        if "PFM" in str(e):
            raise
        raise ValueError(f"{path}: malformed PFM header (width/height are not integers)") from e
    if width <= 0 or height <= 0:
        raise ValueError(
            f"{path}: malformed PFM header (expected positive size, got {width}x{height})"
        )
    raw_scale = _token(f, path, "the scale")
    try:
        scale = float(raw_scale)
    except ValueError as e:
        raise ValueError(
            f"{path}: malformed PFM header (scale {raw_scale!r} is not a number)"
        ) from e
    if scale == 0 or scale != scale:
        raise ValueError(f"{path}: malformed PFM header (expected a non-zero scale, got {scale})")
    byteorder: ByteOrder = "little" if scale < 0 else "big"
    return PFMHeader(width, height, channels, abs(scale), byteorder, f.tell())


def read_pfm_header(path: str | os.PathLike[str]) -> PFMHeader:
    """Read only the header of a PFM file.

    Args:
        path: The file.

    Returns:
        The parsed :class:`PFMHeader`.

    Raises:
        ValueError: Not a PFM file, or a malformed/truncated header (the message names the file).
    """
    p = os.fspath(path)
    with open(p, "rb") as f:
        return _parse_header(f, p)


def read_pfm(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a PFM file into a float32 array in image order (top row first).

    Args:
        path: The file.

    Returns:
        A native-endian, C-contiguous float32 array. Values are returned as stored (the scale
        field only carries the byte order; it does not multiply the data).

    Raises:
        ValueError: Not a PFM file, malformed header or truncated data (the message names the file).

    Shape:
        - output: (H, W) for ``Pf`` files, (H, W, 3) for ``PF`` files.
    """
    p = os.fspath(path)
    with open(p, "rb") as f:
        h = _parse_header(f, p)
        count = h.width * h.height * h.channels
        raw = f.read(4 * count)
    if len(raw) < 4 * count:
        raise ValueError(
            f"{p}: truncated PFM file (expected {4 * count} data bytes for "
            f"{h.width}x{h.height}x{h.channels}, got {len(raw)})"
        )
    dtype = np.dtype("<f4" if h.byteorder == "little" else ">f4")
    data = np.frombuffer(raw, dtype=dtype, count=count)
    shape = (h.height, h.width, 3) if h.channels == 3 else (h.height, h.width)
    data = data.reshape(shape)[::-1]
    return np.ascontiguousarray(data, dtype=np.float32)


def write_pfm(
    path: str | os.PathLike[str],
    array: np.ndarray,
    *,
    scale: float = 1.0,
    byteorder: ByteOrder = "little",
) -> None:
    """Write a float array as a PFM file.

    Args:
        path: Destination file (overwritten).
        array: Image-order data (top row first); converted to float32.
        scale: Absolute value of the scale field (> 0); its sign is set from ``byteorder``.
        byteorder: ``"little"`` (scale written negative, the common choice) or ``"big"``.

    Raises:
        ValueError: Wrong rank/channels or a non-positive scale.
        TypeError: ``array`` is not array-like of real numbers.

    Shape:
        - array: (H, W) or (H, W, 3)
    """
    from ..core.checks import check_choice, check_number

    check_number("scale", scale, minimum=0.0, strict_min=True)
    check_choice("byteorder", byteorder, ("little", "big"))
    a = np.asarray(array)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise TypeError(f"array: expected real numbers, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 3:
        magic = b"PF"
    elif a.ndim == 2:
        magic = b"Pf"
    else:
        raise ValueError(f"array: expected shape (H, W) or (H, W, 3), got {tuple(a.shape)}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"array: expected a non-empty image, got shape {tuple(a.shape)}")
    dtype = np.dtype("<f4" if byteorder == "little" else ">f4")
    body = np.ascontiguousarray(a[::-1], dtype=dtype)
    signed = -float(scale) if byteorder == "little" else float(scale)
    header = magic + b"\n" + f"{a.shape[1]} {a.shape[0]}\n{signed!r}\n".encode("ascii")
    with open(os.fspath(path), "wb") as f:
        f.write(header)
        f.write(body.tobytes())
