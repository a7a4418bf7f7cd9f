"""The header of a ``.npy`` member, read without ``ast`` where it can be (internal API).

numpy reads the header dict with ``ast.literal_eval``. On CPython 3.11, building an AST in two
threads at once can fail with a spurious ``SystemError: AST constructor recursion depth
mismatch`` (python/cpython gh-106905), and the cache is read from threads (the start-up checks
of the adapters and of the OpenStereo plug-in read many files' metadata in a thread pool). The
headers that numpy's writer produces are matched here by a regular expression instead; any
other header falls back to ``ast.literal_eval`` under a lock, so this package's threads never
build ASTs at the same time.
"""

from __future__ import annotations

import ast
import re
import struct
import threading
from typing import Any

import numpy as np

__all__ = ["read_npy_header"]

#: What ``numpy.lib.format.write_array`` writes (the dict's keys in its order, then padding).
_STANDARD = re.compile(
    r"\{'descr': '(?P<descr>[<>|=]?[A-Za-z]\d*)', 'fortran_order': (?P<fortran>True|False), "
    r"'shape': \((?P<shape>(?:\d+, )*(?:\d+,?)?)\), \}"
)
_AST_LOCK = threading.Lock()
_LENGTH = {(1, 0): "<H", (2, 0): "<I", (3, 0): "<I"}


def read_npy_header(f: Any) -> tuple[tuple[int, ...], bool, np.dtype]:
    """``(shape, fortran_order, dtype)`` of the ``.npy`` stream ``f``, left at the data.

    Raises:
        ValueError: Not a ``.npy`` header of version 1.0, 2.0 or 3.0, or a header without
            exactly the keys ``descr``, ``fortran_order`` and ``shape``.
        EOFError: The stream ends inside the header.
    """
    version = np.lib.format.read_magic(f)
    if version not in _LENGTH:
        raise ValueError(f"unsupported .npy version {version}")
    fmt = _LENGTH[version]
    raw = f.read(struct.calcsize(fmt))
    if len(raw) != struct.calcsize(fmt):
        raise EOFError("the .npy header length is cut off")
    (size,) = struct.unpack(fmt, raw)
    data = f.read(size)
    if len(data) != size:
        raise EOFError(f"the .npy header is cut off ({len(data)} of {size} bytes)")
    text = data.decode("utf-8" if version == (3, 0) else "latin1")
    m = _STANDARD.fullmatch(text.rstrip(" \n"))
    if m is not None:
        shape = tuple(int(s) for s in m["shape"].split(",") if s.strip())
        return shape, m["fortran"] == "True", np.dtype(m["descr"])
    with _AST_LOCK:
        try:
            d = ast.literal_eval(text)
        except (SyntaxError, ValueError) as e:
            raise ValueError(f"cannot parse the .npy header {text!r}") from e
    if not isinstance(d, dict) or set(d) != {"descr", "fortran_order", "shape"}:
        raise ValueError(f"expected a .npy header with descr, fortran_order and shape, got {text!r}")
    shape, fortran = d["shape"], d["fortran_order"]
    if not isinstance(shape, tuple) or not all(isinstance(s, int) for s in shape) or not isinstance(fortran, bool):
        raise ValueError(f"expected a shape tuple and a boolean fortran_order, got {text!r}")
    return shape, fortran, np.lib.format.descr_to_dtype(d["descr"])
