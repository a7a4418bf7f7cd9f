"""The target cache: round trip, metadata, authors' files, crops, atomicity, corruption."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from midas_loss.io import (
    CacheFileError,
    load_target,
    read_metadata,
    read_target_shape,
    save_target,
    verify_target,
)
from midas_loss.io import cache as cache_mod


def params(k: int = 3, h: int = 9, w: int = 13, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(k, 3, h, w, generator=g) * torch.tensor([1.0, 40.0, 2.0]).view(1, 3, 1, 1)
    p[-1, 0] = 0
    p[-1, 1] = 0
    p[-1, 2] = 1
    return p


def test_round_trip_float16_and_metadata(tmp_path: Path) -> None:
    p = params()
    meta = {"format_version": 1, "image_size": [9, 13], "num_slots": 3, "hparams": {"radius": 3.0}}
    n = save_target(tmp_path / "a" / "b.npz", p, meta)
    f = tmp_path / "a" / "b.npz"
    assert n == f.stat().st_size
    got = load_target(f)
    assert got.dtype == torch.float32 and got.shape == (3, 3, 9, 13)
    torch.testing.assert_close(got, p.half().float(), rtol=0, atol=0)
    assert read_metadata(f) == meta
    assert verify_target(f) == meta
    assert read_target_shape(f) == (3, 3, 9, 13)
    # a plain np.load sees the authors' layout (key 'arr', float16) plus 'meta'
    with np.load(f) as z:
        assert sorted(z.files) == ["arr", "meta"] and z["arr"].dtype == np.float16
    assert list(tmp_path.joinpath("a").iterdir()) == [f]  # no temporary left


def test_float32_and_compresslevel(tmp_path: Path) -> None:
    p = params(seed=1)
    save_target(tmp_path / "f.npz", p, None, dtype="float32", compresslevel=0)
    torch.testing.assert_close(load_target(tmp_path / "f.npz"), p, rtol=0, atol=0)
    assert read_metadata(tmp_path / "f.npz") is None
    with zipfile.ZipFile(tmp_path / "f.npz") as z:
        assert z.getinfo("arr.npy").compress_type == zipfile.ZIP_STORED


def test_bytes_are_deterministic(tmp_path: Path) -> None:
    p = params(seed=2)
    save_target(tmp_path / "x.npz", p, {"a": 1})
    save_target(tmp_path / "y.npz", p.numpy(), {"a": 1})
    assert (tmp_path / "x.npz").read_bytes() == (tmp_path / "y.npz").read_bytes()


def test_reads_authors_release_files(tmp_path: Path) -> None:
    """The release writes np.savez_compressed(name, arr=modes) with modes (5, 3, H, W) float16."""
    a = params(k=5, h=6, w=8, seed=3).numpy().astype(np.float16)
    np.savez_compressed(tmp_path / "0006.npz", arr=a)
    got = load_target(tmp_path / "0006.npz")
    np.testing.assert_array_equal(got.numpy(), a.astype(np.float32))
    assert (
        read_metadata(tmp_path / "0006.npz") is None
        and verify_target(tmp_path / "0006.npz") is None
    )
    np.testing.assert_array_equal(
        load_target(tmp_path / "0006.npz", crop=(1, 2, 4, 5)).numpy(), a[:, :, 1:5, 2:7]
    )
    np.savez(tmp_path / "fortran.npz", arr=np.asfortranarray(a))  # any layout np.savez gives
    np.testing.assert_array_equal(
        load_target(tmp_path / "fortran.npz", crop=(0, 1, 2, 3)).numpy(), a[:, :, :2, 1:4]
    )


@pytest.mark.parametrize("crop", [(0, 0, 9, 13), (2, 3, 4, 5), (8, 12, 1, 1), (0, 5, 9, 1)])
def test_crop_equals_slice_of_full(tmp_path: Path, crop: tuple[int, int, int, int]) -> None:
    p = params(k=4, seed=4)
    save_target(tmp_path / "c.npz", p, {"x": 1})
    t, lf, h, w = crop
    torch.testing.assert_close(
        load_target(tmp_path / "c.npz", crop=crop),
        load_target(tmp_path / "c.npz")[:, :, t : t + h, lf : lf + w],
    )


def test_crop_streams_without_full_decode(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A crop never allocates the full array: reads stay below one plane's rows + the chunk."""
    p = params(k=5, h=200, w=300, seed=5)
    save_target(tmp_path / "s.npz", p, None)
    sizes: list[int] = []
    real = cache_mod._read_exact

    def spy(f, n, path):
        sizes.append(n)
        return real(f, n, path)

    monkeypatch.setattr(cache_mod, "_read_exact", spy)
    out = load_target(tmp_path / "s.npz", crop=(50, 10, 20, 30))
    assert out.shape == (5, 3, 20, 30)
    assert max(sizes) <= max(20 * 300 * 2, cache_mod._CHUNK) < p.numel() * 2


def test_crop_validation(tmp_path: Path) -> None:
    save_target(tmp_path / "v.npz", params(), None)
    with pytest.raises(ValueError, match=r"crop: expected a window inside the 9x13 target"):
        load_target(tmp_path / "v.npz", crop=(5, 0, 5, 13))
    with pytest.raises(ValueError, match="top, left, height, width"):
        load_target(tmp_path / "v.npz", crop=(0, 0, 1))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="integers"):
        load_target(tmp_path / "v.npz", crop=(0.5, 0, 1, 1))  # type: ignore[arg-type]


def test_truncated_and_corrupt_files_are_named(tmp_path: Path) -> None:
    f = tmp_path / "t.npz"
    save_target(f, params(k=4, h=40, w=50, seed=6), {"image_size": [40, 50]})
    raw = f.read_bytes()
    for cut in (10, len(raw) // 2, len(raw) - 3):
        f.write_bytes(raw[:cut])
        with pytest.raises(CacheFileError, match=r"t\.npz: .*(truncated|corrupt)"):
            load_target(f)
        with pytest.raises(CacheFileError, match=r"t\.npz"):
            verify_target(f, full=False)
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0x55
    f.write_bytes(bytes(flipped))
    with pytest.raises(CacheFileError, match=r"t\.npz: corrupt"):
        verify_target(f)
    with pytest.raises(CacheFileError, match=r"no such cache file"):
        load_target(tmp_path / "missing.npz")
    f.write_bytes(b"")
    with pytest.raises(CacheFileError, match=r"not a readable \.npz"):
        load_target(f)


def test_malformed_contents(tmp_path: Path) -> None:
    np.savez(tmp_path / "k.npz", other=np.zeros(3))
    with pytest.raises(CacheFileError, match="expected an 'arr' entry"):
        load_target(tmp_path / "k.npz")
    np.savez(tmp_path / "s.npz", arr=np.zeros((2, 4, 3, 3), np.float16))
    with pytest.raises(CacheFileError, match=r"shape \(K, 3, H, W\)"):
        load_target(tmp_path / "s.npz")
    np.savez(tmp_path / "i.npz", arr=np.zeros((2, 3, 3, 3), np.int32))
    with pytest.raises(CacheFileError, match="floating-point"):
        load_target(tmp_path / "i.npz")
    save_target(tmp_path / "m.npz", params(), {"image_size": [8, 13]})
    with pytest.raises(CacheFileError, match="image_size"):
        verify_target(tmp_path / "m.npz", full=False)


def test_atomic_write_keeps_old_file_on_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    f = tmp_path / "a.npz"
    old = params(seed=7)
    save_target(f, old, {"v": 1})
    before = f.read_bytes()

    def boom(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        save_target(f, params(seed=8), {"v": 2})
    assert f.read_bytes() == before and sorted(x.name for x in tmp_path.iterdir()) == ["a.npz"]


def test_save_validation(tmp_path: Path) -> None:
    with pytest.raises(
        ValueError, match=r"params: expected shape \(K, 3, H, W\), got \(3, 9, 13\)"
    ):
        save_target(tmp_path / "x.npz", params()[0], None)
    with pytest.raises(TypeError, match="floating-point"):
        save_target(tmp_path / "x.npz", np.zeros((1, 3, 2, 2), np.int64), None)
    with pytest.raises(ValueError, match="dtype"):
        save_target(tmp_path / "x.npz", params(), None, dtype="bfloat16")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="JSON"):
        save_target(tmp_path / "x.npz", params(), {"bad": object()})
    with pytest.raises(ValueError, match="compresslevel"):
        save_target(tmp_path / "x.npz", params(), None, compresslevel=10)
    save_target(tmp_path / "bf.npz", params().bfloat16(), None)  # any floating tensor dtype
    assert not [x for x in tmp_path.iterdir() if x.name.endswith(".tmp")]


def test_cached_target_names_the_files_target(tmp_path: Path) -> None:
    from midas_loss.io.cache import DEFAULT_TARGET, cached_target

    save_target(tmp_path / "adl.npz", params(), {"settings": {"target": "adl", "dtype": "float16"}})
    save_target(tmp_path / "old.npz", params(), {"settings": {"preset": "paper"}})  # before the field
    save_target(tmp_path / "bare.npz", params(), None)  # the authors' files
    assert cached_target(read_metadata(tmp_path / "adl.npz")) == "adl"
    assert cached_target(read_metadata(tmp_path / "old.npz")) == DEFAULT_TARGET == "midas"
    assert cached_target(read_metadata(tmp_path / "bare.npz")) is None
    assert cached_target({"settings": "not a mapping"}) is None
