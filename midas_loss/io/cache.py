"""The target cache: one file per image holding its mode parameters (K, 3, H, W) and metadata.

Format (chosen by measurement, see ``benchmarks/cache_table.py`` and the docs): a compressed NumPy ``.npz``
(a zip of ``.npy`` members, DEFLATE) with

* ``arr``: the parameters (K, 3, H, W), channels (w, mu, b), float16 by default (float32
  allowed). This is the key and layout of the authors' released cache, so their files load
  unchanged and ours load in their training script.
* ``meta``: UTF-8 JSON as a 1-D uint8 array: format name and version, package version, preset,
  all target hyper-parameters, number of bins, ensemble description, image size, generation
  settings. Authors' files have no ``meta`` (:func:`read_metadata` returns ``None``).
  ``meta["settings"]["target"]`` names the target the parameters are (``"midas"``, ``"adl"``;
  :func:`cached_target`): files of ``midas-loss generate`` before ADL caches existed lack it
  and are MIDAS's.

DEFLATE level 6 is the default; ``compresslevel=0`` stores uncompressed for users who prefer
read speed to disk space.

Writes are atomic: the file is written to a temporary file in the destination folder, flushed
and fsync'ed, then renamed over the destination (``os.replace``); a crash leaves either the old
file, no file, or an ignorable ``.<name>.<random>.tmp`` file, never a partial cache file. The zip
entries carry a fixed timestamp, so the same parameters and metadata always give the same bytes.

:func:`load_target` with a ``crop`` decompresses the whole ``arr`` entry (DEFLATE cannot
seek: the rows above and below the window are decoded and discarded in 1 MiB steps, and the
entry is read to its end so that zipfile checks the CRC), so its time is that of a full decode.
Only the window is kept: its memory is the crop's rows at full width for one (w, mu, b) plane,
a 1 MiB buffer and the output.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
import zipfile
import zlib
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from ..core.checks import check_choice, check_number
from .npyheader import read_npy_header

__all__ = [
    "CACHE_SUFFIX",
    "DEFAULT_TARGET",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TARGET_KEY",
    "CacheFileError",
    "cached_target",
    "load_target",
    "read_metadata",
    "read_target_shape",
    "save_target",
    "verify_target",
]

CACHE_SUFFIX = ".npz"
FORMAT_NAME = "midas-loss-target"
FORMAT_VERSION = 1
CacheDtype = Literal["float16", "float32"]
#: The key of the target's name in a cache file's ``settings``.
TARGET_KEY = "target"
#: The target of files whose settings name none (written before other targets could be cached).
DEFAULT_TARGET = "midas"
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_CHUNK = 1 << 20


class CacheFileError(ValueError):
    """A cache file that cannot be read back: missing, truncated, corrupt or malformed.

    The message starts with the file name.
    """


def _as_array(params: Tensor | np.ndarray, dtype: CacheDtype) -> np.ndarray:
    if isinstance(params, Tensor):
        params = params.detach().to("cpu", torch.float32).numpy()
    a = np.asarray(params)
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"params: expected a floating-point array, got dtype {a.dtype}")
    if a.ndim != 4 or a.shape[1] != 3:
        raise ValueError(f"params: expected shape (K, 3, H, W), got {tuple(a.shape)}")
    return np.ascontiguousarray(a, dtype=np.dtype(dtype))


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=False)
    return buf.getvalue()


def save_target(
    path: str | os.PathLike[str],
    params: Tensor | np.ndarray,
    metadata: Mapping[str, Any] | None = None,
    *,
    dtype: CacheDtype = "float16",
    compresslevel: int = 6,
) -> int:
    """Write one image's mode parameters (and metadata) atomically.

    Args:
        path: Destination (``.npz``); parent folders are created.
        params: Mode parameters (w, mu, b) of one image.
        metadata: JSON-serialisable mapping stored under ``meta`` (``None``: no ``meta`` entry,
            like the authors' files).
        dtype: Stored dtype, ``"float16"`` (default, the authors' choice) or ``"float32"``.
        compresslevel: DEFLATE level 0 (store) .. 9.

    Returns:
        The size of the written file in bytes.

    Shape:
        - params: (K, 3, H, W)
    """
    check_choice("dtype", dtype, ("float16", "float32"))
    check_number("compresslevel", compresslevel, minimum=0, maximum=9, integer=True)
    a = _as_array(params, dtype)
    entries = [("arr.npy", _npy_bytes(a))]
    if metadata is not None:
        try:
            text = json.dumps(dict(metadata), sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise ValueError(f"metadata: expected a JSON-serialisable mapping ({e})") from e
        entries.append(
            ("meta.npy", _npy_bytes(np.frombuffer(text.encode("utf-8"), dtype=np.uint8)))
        )
    p = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(p))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(p) + ".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as raw:
            method = zipfile.ZIP_DEFLATED if compresslevel > 0 else zipfile.ZIP_STORED
            with zipfile.ZipFile(raw, "w", allowZip64=True) as zf:
                for name, data in entries:
                    info = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
                    info.external_attr = 0o644 << 16
                    zf.writestr(info, data, compress_type=method, compresslevel=compresslevel)
            raw.flush()
            os.fsync(raw.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename durable (POSIX; not on Windows)
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return os.path.getsize(p)


def _open(path: str) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except FileNotFoundError as e:
        raise CacheFileError(f"{path}: no such cache file") from e
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise CacheFileError(f"{path}: not a readable .npz file (truncated or corrupt: {e})") from e


def _read_header(f: Any, path: str, member: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        shape, fortran, dtype = read_npy_header(f)  # no ast for numpy's own headers (thread-safe)
    except (ValueError, EOFError, zipfile.BadZipFile, zlib.error, OSError) as e:
        raise CacheFileError(f"{path}: member {member!r} has no valid .npy header ({e})") from e
    return tuple(shape), bool(fortran), np.dtype(dtype)


def _read_exact(f: Any, n: int, path: str) -> bytes:
    try:
        data = f.read(n)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as e:
        raise CacheFileError(f"{path}: corrupt data ({e})") from e
    if len(data) != n:
        raise CacheFileError(f"{path}: truncated data (expected {n} more bytes, got {len(data)})")
    return data


def _check_shape(shape: tuple[int, ...], dtype: np.dtype, path: str) -> None:
    if len(shape) != 4 or shape[1] != 3:
        raise CacheFileError(f"{path}: expected 'arr' of shape (K, 3, H, W), got {shape}")
    if dtype.kind != "f":
        raise CacheFileError(f"{path}: expected a floating-point 'arr', got dtype {dtype}")


def _members(zf: zipfile.ZipFile, path: str) -> set[str]:
    names = set(zf.namelist())
    if "arr.npy" not in names:
        raise CacheFileError(f"{path}: expected an 'arr' entry, found {sorted(names)}")
    return names


def _read_meta(zf: zipfile.ZipFile, path: str) -> dict[str, Any] | None:
    if "meta.npy" not in zf.namelist():
        return None
    try:
        with zf.open("meta.npy") as f:
            shape, _fortran, dtype = _read_header(f, path, "meta")
            if len(shape) != 1 or dtype != np.uint8:
                raise CacheFileError(f"{path}: expected 'meta' as 1-D uint8, got {shape} {dtype}")
            text = _read_exact(f, shape[0], path)
            _read_exact(f, 0, path)
        meta = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, zipfile.BadZipFile, zlib.error) as e:
        raise CacheFileError(f"{path}: unreadable metadata ({e})") from e
    if not isinstance(meta, dict):
        raise CacheFileError(f"{path}: expected metadata to be a JSON object")
    return meta


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The metadata of a cache file, or ``None`` for a file without it (authors' release).

    Raises:
        CacheFileError: The file is missing, truncated, corrupt or not a target file.
    """
    p = os.fspath(path)
    with _open(p) as zf:
        _members(zf, p)
        return _read_meta(zf, p)


def cached_target(meta: Mapping[str, Any] | None) -> str | None:
    """The target a cache file's parameters are, from its metadata (:func:`read_metadata`).

    Returns:
        ``meta["settings"]["target"]`` (``"midas"``, ``"adl"``), :data:`DEFAULT_TARGET` for
        settings without it (files written before other targets could be cached), or ``None``
        when there are no settings to tell (the authors' files, hand-made ones).
    """
    settings = meta.get("settings") if isinstance(meta, Mapping) else None
    if not isinstance(settings, Mapping):
        return None
    return str(settings.get(TARGET_KEY, DEFAULT_TARGET))


def read_target_shape(path: str | os.PathLike[str]) -> tuple[int, int, int, int]:
    """The shape (K, 3, H, W) of a cache file's parameters, from its header only.

    Raises:
        CacheFileError: The file is missing, truncated, corrupt or not a target file.
    """
    p = os.fspath(path)
    with _open(p) as zf:
        _members(zf, p)
        try:
            with zf.open("arr.npy") as f:
                shape, _fortran, dtype = _read_header(f, p, "arr")
        except (zipfile.BadZipFile, zlib.error, OSError) as e:
            raise CacheFileError(f"{p}: corrupt 'arr' entry ({e})") from e
    _check_shape(shape, dtype, p)
    k, c, h, w = shape
    return k, c, h, w


def _check_crop(crop: tuple[int, int, int, int], h: int, w: int, path: str) -> None:
    if len(crop) != 4:
        raise ValueError(f"crop: expected (top, left, height, width), got {crop!r}")
    top, left, ch, cw = crop
    for name, v in zip(("top", "left", "height", "width"), crop, strict=True):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"crop: expected integers (top, left, height, width), got {name}={v!r}")
    if top < 0 or left < 0 or ch < 1 or cw < 1 or top + ch > h or left + cw > w:
        raise ValueError(
            f"crop: expected a window inside the {h}x{w} target of {path}, got "
            f"(top={top}, left={left}, height={ch}, width={cw})"
        )


def load_target(
    path: str | os.PathLike[str], crop: tuple[int, int, int, int] | None = None
) -> Tensor:
    """Read one image's mode parameters from a cache file (ours or the authors' ``.npz``).

    Args:
        path: The cache file.
        crop: Optional window ``(top, left, height, width)`` in image pixels. Only the window is
            kept while the data is decoded (all of it is still decompressed: the time is that
            of a full read; peak memory is the window's rows plus a 1 MiB buffer).

    Returns:
        float32 parameters (w, mu, b).

    Raises:
        CacheFileError: Missing, truncated or corrupt file, or an ``arr`` that is not
            (K, 3, H, W) floating point; the message names the file.
        ValueError: A crop outside the target.

    Shape:
        - output: (K, 3, H, W), or (K, 3, height, width) with ``crop``.
    """
    p = os.fspath(path)
    with _open(p) as zf:
        _members(zf, p)
        try:
            f = zf.open("arr.npy")
        except (zipfile.BadZipFile, zlib.error, OSError, NotImplementedError) as e:
            raise CacheFileError(f"{p}: corrupt 'arr' entry ({e})") from e
        with f:
            shape, fortran, dtype = _read_header(f, p, "arr")
            _check_shape(shape, dtype, p)
            k, _, h, w = shape
            if crop is not None:
                _check_crop(crop, h, w, p)
            if crop is None or fortran:
                nbytes = int(np.prod(shape)) * dtype.itemsize
                flat = np.frombuffer(_read_exact(f, nbytes, p), dtype=dtype)
                order = "F" if fortran else "C"
                out = flat.reshape(shape, order=order)
                if crop is not None:
                    top, left, ch, cw = crop
                    out = out[:, :, top : top + ch, left : left + cw]
                out = np.array(out, dtype=np.float32, order="C")  # a writable copy
            else:
                top, left, ch, cw = crop
                row = w * dtype.itemsize
                out = np.empty((k * 3, ch, cw), dtype=np.float32)
                for plane in range(k * 3):
                    _skip(f, top * row, p)
                    block = np.frombuffer(_read_exact(f, ch * row, p), dtype=dtype).reshape(ch, w)
                    out[plane] = block[:, left : left + cw]
                    _skip(f, (h - top - ch) * row, p)
                out = out.reshape(k, 3, ch, cw)
            _read_exact(f, 0, p)
            try:  # reading to the end makes zipfile check the CRC
                rest = f.read(1)
            except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as e:
                raise CacheFileError(f"{p}: corrupt data ({e})") from e
            if rest:
                raise CacheFileError(f"{p}: 'arr' entry is longer than its header says")
    return torch.from_numpy(out)


def _skip(f: Any, n: int, path: str) -> None:
    while n > 0:
        step = min(n, _CHUNK)
        _read_exact(f, step, path)
        n -= step


def verify_target(path: str | os.PathLike[str], *, full: bool = True) -> dict[str, Any] | None:
    """Check that a cache file reads back; return its metadata (``None`` for authors' files).

    Args:
        path: The cache file.
        full: Decode all the data and check the zip CRCs (default). ``False`` checks only the zip
            directory, the headers and the metadata (catches truncation, not bit flips).

    Raises:
        CacheFileError: Missing, truncated, corrupt or malformed (the message names the file),
            or metadata whose ``image_size``/``num_slots`` disagree with ``arr``.
    """
    p = os.fspath(path)
    with _open(p) as zf:
        _members(zf, p)
        meta = _read_meta(zf, p)
        info = zf.getinfo("arr.npy")
        try:
            with zf.open(info) as f:
                shape, _fortran, dtype = _read_header(f, p, "arr")
        except (zipfile.BadZipFile, zlib.error, OSError) as e:
            raise CacheFileError(f"{p}: corrupt 'arr' entry ({e})") from e
        _check_shape(shape, dtype, p)
        if meta is not None:
            size = meta.get("image_size")
            if size is not None and list(size) != [shape[2], shape[3]]:
                raise CacheFileError(
                    f"{p}: metadata image_size {size} disagrees with 'arr' shape {shape}"
                )
            slots = meta.get("num_slots")
            if slots is not None and slots != shape[0]:
                raise CacheFileError(
                    f"{p}: metadata num_slots {slots} disagrees with 'arr' shape {shape}"
                )
    if full:
        load_target(p)
    return meta
