"""midas_loss.io.npyheader: .npy headers read like numpy reads them, without ast for the headers
numpy writes (ast is not thread-safe on CPython 3.11: gh-106905), also from many threads."""

from __future__ import annotations

import ast
import io
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from midas_loss.io import read_metadata, save_target
from midas_loss.io.npyheader import read_npy_header

ARRAYS = [
    np.zeros((2, 3, 4, 5), np.float16),
    np.zeros((15,), np.uint8),
    np.zeros((), np.float64),
    np.asfortranarray(np.zeros((3, 4), np.float32)),
    np.zeros((0, 3, 1, 1), ">f4"),
    np.zeros((7, 1), np.bool_),
]


def _npy(a: np.ndarray, version: tuple[int, int] | None) -> io.BytesIO:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, version=version)
    buf.seek(0)
    return buf


@pytest.mark.parametrize("version", [None, (1, 0), (2, 0), (3, 0)])
def test_numpys_headers_without_ast(version: tuple[int, int] | None, monkeypatch: pytest.MonkeyPatch) -> None:
    def numpys(a: np.ndarray) -> tuple:  # numpy's own reading of the same bytes
        r = np.lib.format.read_array(_npy(a, version))
        return r.shape, bool(r.flags.f_contiguous and not r.flags.c_contiguous), r.dtype

    want = [numpys(a) for a in ARRAYS]

    def no_ast(_: str) -> None:
        raise AssertionError("ast.literal_eval was called")

    monkeypatch.setattr(ast, "literal_eval", no_ast)
    for a, (shape, fortran, dtype) in zip(ARRAYS, want, strict=True):
        f = _npy(a, version)
        assert read_npy_header(f) == (tuple(shape), fortran, dtype), a
        assert len(f.read()) == a.nbytes  # left at the data
    assert want[3][1] is True  # the Fortran-ordered one says so


def test_other_headers_fall_back_to_numpys_reading() -> None:
    text = "{'shape': (3, 2), 'descr': [('x', '<f4'), ('y', '<i2')], 'fortran_order': False}"
    header = text.encode("latin1") + b" " * (63 - len(text) % 64) + b"\n"
    f = io.BytesIO(np.lib.format.magic(1, 0) + len(header).to_bytes(2, "little") + header)
    shape, fortran, dtype = read_npy_header(f)
    assert shape == (3, 2) and not fortran and dtype.names == ("x", "y")
    for bad, match in [(b"{'shape': (3,)}", r"expected a \.npy header with descr"), (b"{'shape': ", "cannot parse")]:
        with pytest.raises(ValueError, match=match):
            read_npy_header(io.BytesIO(np.lib.format.magic(1, 0) + len(bad).to_bytes(2, "little") + bad))
    with pytest.raises(EOFError, match="cut off"):
        read_npy_header(io.BytesIO(np.lib.format.magic(1, 0) + (80).to_bytes(2, "little") + b"{'descr'"))
    with pytest.raises(ValueError, match=r"unsupported \.npy version"):
        read_npy_header(io.BytesIO(np.lib.format.magic(4, 0) + b"\0\0"))


def test_metadata_from_many_threads(tmp_path: Path) -> None:
    paths = []
    for i in range(16):
        p = os.fspath(tmp_path / f"{i}.npz")
        save_target(p, np.zeros((2, 3, 4, 5), np.float32), {"num_bins": 8 + i})
        paths.append(p)
    with ThreadPoolExecutor(8) as pool:
        metas = list(pool.map(read_metadata, paths * 8))
    assert [m["num_bins"] for m in metas] == [8 + i for i in range(16)] * 8
