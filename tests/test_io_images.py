"""PNG/JPEG images, KITTI 16-bit PNG disparities, the disparity dispatcher."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("PIL")
from PIL import Image

from midas_loss.io import (
    image_to_tensor,
    read_disparity,
    read_image,
    read_kitti_disparity,
    write_kitti_disparity,
    write_pfm,
)
from midas_loss.io.images import IMAGENET_MEAN, IMAGENET_STD


def test_read_image_rgb_grey_rgba_jpeg(tmp_path: Path) -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgb)
    grey = rgb[..., 0]
    Image.fromarray(grey).save(tmp_path / "g.png")
    got = read_image(tmp_path / "g.png")
    assert got.shape == (5, 7, 3) and (got == grey[..., None]).all()
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 7, np.uint8)], 2)
    Image.fromarray(rgba).save(tmp_path / "r.png")
    np.testing.assert_array_equal(read_image(tmp_path / "r.png"), rgb)
    flat = np.full((16, 16, 3), 100, np.uint8)
    Image.fromarray(flat).save(tmp_path / "j.jpg", quality=95)
    assert np.abs(read_image(tmp_path / "j.jpg").astype(int) - 100).max() <= 2


def test_image_to_tensor() -> None:
    img = np.random.default_rng(1).integers(0, 256, (3, 4, 3), dtype=np.uint8)
    t = image_to_tensor(img, "unit")
    assert t.shape == (3, 3, 4) and t.dtype == torch.float32
    for c in range(3):
        for y in range(3):
            for x in range(4):
                assert abs(float(t[c, y, x]) - img[y, x, c] / 255) < 1e-7
                ref = (img[y, x, c] / 255 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
                assert abs(float(image_to_tensor(img)[c, y, x]) - ref) < 1e-5
    with pytest.raises(ValueError, match="normalize"):
        image_to_tensor(img, "zscore")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="uint8"):
        image_to_tensor(img.astype(np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        image_to_tensor(img[..., 0])


def test_kitti_png_value_over_256_and_invalid(tmp_path: Path) -> None:
    raw = np.array([[0, 256, 513], [65535, 1, 0]], dtype=np.uint16)
    Image.fromarray(raw).save(tmp_path / "k.png")
    d = read_kitti_disparity(tmp_path / "k.png")
    assert d.dtype == np.float32
    expected = np.array([[np.nan, 1.0, 513 / 256], [65535 / 256, 1 / 256, np.nan]], np.float32)
    np.testing.assert_array_equal(d, expected)  # NaN where stored 0
    np.testing.assert_array_equal(
        read_kitti_disparity(tmp_path / "k.png", invalid=0.0), np.nan_to_num(expected)
    )
    np.testing.assert_array_equal(read_disparity(tmp_path / "k.png"), expected)


def test_kitti_writer_round_trip(tmp_path: Path) -> None:
    d = np.array([[1.5, np.inf, -2.0], [0.0, 100.25, np.nan]], np.float32)
    write_kitti_disparity(tmp_path / "w.png", d)
    got = read_kitti_disparity(tmp_path / "w.png")
    np.testing.assert_array_equal(
        got, np.array([[1.5, np.nan, np.nan], [np.nan, 100.25, np.nan]], np.float32)
    )


def test_eight_bit_png_is_not_a_kitti_disparity(tmp_path: Path) -> None:
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "e.png")
    with pytest.raises(ValueError, match=r"e\.png: expected a 16-bit single-channel PNG.*'L'"):
        read_kitti_disparity(tmp_path / "e.png")


def test_read_disparity_dispatch(tmp_path: Path) -> None:
    a = np.array([[1.0, np.inf], [3.0, 4.0]], np.float32)
    write_pfm(tmp_path / "d.pfm", a)
    np.testing.assert_array_equal(read_disparity(tmp_path / "d.pfm"), a)  # inf kept (Middlebury)
    write_pfm(tmp_path / "c.pfm", np.stack([a, a + 1, a + 2], -1))
    np.testing.assert_array_equal(read_disparity(tmp_path / "c.pfm"), a)
    np.save(tmp_path / "n.npy", a.astype(np.float64))
    got = read_disparity(tmp_path / "n.npy")
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, a)
    np.save(tmp_path / "bad.npy", np.zeros(3))
    with pytest.raises(ValueError, match="2-D"):
        read_disparity(tmp_path / "bad.npy")
    with pytest.raises(ValueError, match=r"extension '\.exr'"):
        read_disparity(tmp_path / "x.exr")
    write_pfm(tmp_path / "p.bin", a)
    np.testing.assert_array_equal(read_disparity(tmp_path / "p.bin", fmt="pfm"), a)


def test_missing_pillow_names_the_extra(tmp_path, monkeypatch) -> None:
    import sys

    import numpy as np

    from midas_loss.io import (
        read_disparity,
        read_image,
        read_kitti_disparity,
        write_kitti_disparity,
    )

    monkeypatch.setitem(sys.modules, "PIL", None)  # "import PIL" now raises ImportError
    png = tmp_path / "x.png"
    for call in (
        lambda: read_image(png),
        lambda: read_kitti_disparity(png),
        lambda: read_disparity(png),
        lambda: write_kitti_disparity(png, np.ones((2, 2))),
    ):
        with pytest.raises(ImportError, match=r"midas-loss\[cli\]"):
            call()
