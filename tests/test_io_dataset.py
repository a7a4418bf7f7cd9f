"""StereoTargetDataset: aligned crops from a file list and a cache; student-only augmentation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("PIL")
from PIL import Image

from midas_loss.io import (
    StereoTargetDataset,
    color_jitter,
    occlude_rectangle,
    save_target,
    write_kitti_disparity,
    write_pfm,
)

H, W = 24, 40


def build(root: Path, n: int = 3, k: int = 2, kitti: bool = False) -> Path:
    """Pairs whose pixels, disparity and target all encode the pixel coordinate."""
    y, x = np.mgrid[0:H, 0:W]
    lines = []
    for i in range(n):
        left = np.stack([x * 6, y * 10, np.full_like(x, i * 50)], -1).astype(np.uint8)
        right = np.stack([x * 6, y * 10, np.full_like(x, 200)], -1).astype(np.uint8)
        Image.fromarray(left).save(root / f"l{i}.png")
        Image.fromarray(right).save(root / f"r{i}.png")
        disp = (1 + x + 0.01 * y).astype(np.float32)
        name = f"d{i}.png" if kitti else f"d{i}.pfm"
        (write_kitti_disparity if kitti else write_pfm)(root / name, disp)
        p = np.zeros((k + i % 2, 3, H, W), np.float32)  # K differs between files
        p[:, 2] = 1
        p[0, 0] = 1
        p[0, 1] = disp
        p[0, 2] = y
        save_target(root / "cache" / name.replace(".pfm", ".npz").replace(".png", ".npz"), p, None)
        lines.append(f"l{i}.png r{i}.png {name}")
    (root / "list.txt").write_text("\n".join(lines) + "\n")
    return root / "list.txt"


@pytest.mark.parametrize("kitti", [False, True])
def test_crops_are_aligned(tmp_path: Path, kitti: bool) -> None:
    lst = build(tmp_path, kitti=kitti)
    ds = StereoTargetDataset(
        lst, tmp_path, tmp_path / "cache", (8, 16), normalize="unit", num_slots=4, seed=3
    )
    assert len(ds) == 3
    for i in range(3):
        left, right, disp, target = ds[i]
        assert (
            left.shape == right.shape == (3, 8, 16)
            and disp.shape == (8, 16)
            and target.shape == (4, 3, 8, 16)
        )
        col = torch.round(left[0] * 255 / 6)
        row = torch.round(left[1] * 255 / 10)
        torch.testing.assert_close(
            disp, (1 + col + 0.01 * row), atol=0.01 if kitti else 1e-5, rtol=0
        )
        torch.testing.assert_close(target[0, 1], disp, atol=0.025, rtol=0)  # float16 + 1/256 steps
        torch.testing.assert_close(target[0, 2], row)
        # padding slots are empty
        assert bool((target[3, 0] == 0).all() and (target[3, 2] == 1).all())


def test_seeded_items_repeat_and_epochs_differ(tmp_path: Path) -> None:
    lst = build(tmp_path)
    ds = StereoTargetDataset(
        lst, tmp_path, tmp_path / "cache", (8, 16), seed=0, jitter=True, occlusion=True
    )
    a, b = ds[1], ds[1]
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)
    ds.set_epoch(1)
    c = ds[1]
    assert not torch.equal(a[2], c[2]) or not torch.equal(a[0], c[0])


def test_augmentation_touches_only_network_input(tmp_path: Path) -> None:
    lst = build(tmp_path)
    plain = StereoTargetDataset(lst, tmp_path, tmp_path / "cache", (8, 16), seed=7, num_slots=3)
    aug = StereoTargetDataset(
        lst, tmp_path, tmp_path / "cache", (8, 16), seed=7, num_slots=3, jitter=True, occlusion=True
    )
    for i in range(3):
        p, a = plain[i], aug[i]
        torch.testing.assert_close(p[2], a[2])  # disparity untouched (same crop)
        torch.testing.assert_close(p[3], a[3])  # target untouched
        assert not torch.equal(p[0], a[0])  # jittered left image


def test_whole_images_and_stacking(tmp_path: Path) -> None:
    lst = build(tmp_path)
    ds = StereoTargetDataset(lst, tmp_path, tmp_path / "cache", None, num_slots=3)
    loader = torch.utils.data.DataLoader(ds, batch_size=3)
    left, _right, _disp, target = next(iter(loader))
    assert left.shape == (3, 3, H, W) and target.shape == (3, 3, 3, H, W)


def test_dataset_errors(tmp_path: Path) -> None:
    lst = build(tmp_path)
    with pytest.raises(ValueError, match=r"has 3 slots, more than num_slots=2"):
        StereoTargetDataset(lst, tmp_path, tmp_path / "cache", (8, 8), num_slots=2)[1]
    with pytest.raises(ValueError, match="no larger than the image"):
        StereoTargetDataset(lst, tmp_path, tmp_path / "cache", (64, 8))[0]
    with pytest.raises(ValueError, match="normalize"):
        StereoTargetDataset(lst, tmp_path, tmp_path / "cache", normalize="bad")  # type: ignore[arg-type]
    with pytest.raises(IndexError, match="index"):
        StereoTargetDataset(lst, tmp_path, tmp_path / "cache")[3]
    save_target(tmp_path / "cache" / "d2.npz", np.zeros((1, 3, H - 1, W), np.float32), None)
    with pytest.raises(
        ValueError, match=r"d2\.npz: expected a target of the image size 24x40, got 23x40"
    ):
        StereoTargetDataset(lst, tmp_path, tmp_path / "cache", (8, 8))[2]
    (tmp_path / "cache" / "d0.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"d0\.npz"):
        StereoTargetDataset(lst, tmp_path, tmp_path / "cache", (8, 8))[0]


def test_color_jitter_properties() -> None:
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 6, 9, generator=g)
    out = color_jitter(img, g)
    assert out.shape == img.shape and float(out.min()) >= 0 and float(out.max()) <= 1
    same = color_jitter(img, g, brightness=0, contrast=0, saturation=0, hue=0, gamma=0)
    torch.testing.assert_close(same, img)
    # a pure hue rotation by half a turn maps red to cyan
    red = torch.zeros(3, 1, 1)
    red[0] = 1
    from midas_loss.io.dataset import _shift_hue

    torch.testing.assert_close(_shift_hue(red, 0.5)[:, 0, 0], torch.tensor([0.0, 1.0, 1.0]))
    torch.testing.assert_close(_shift_hue(img, 0.0), img, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="hue"):
        color_jitter(img, g, hue=0.7)
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        color_jitter(img[:1], g)


def test_occlusion_fills_a_rectangle_with_the_mean() -> None:
    g = torch.Generator().manual_seed(1)
    img = torch.rand(3, 60, 80, generator=g)
    out = occlude_rectangle(img, g, probability=1.0, half_height=(5, 10), half_width=(5, 10))
    changed = (out != img).any(0)
    rows, cols = changed.any(1).nonzero().flatten(), changed.any(0).nonzero().flatten()
    assert 10 <= len(rows) <= 20 and 10 <= len(cols) <= 20
    box = out[:, int(rows[0]) : int(rows[-1]) + 1, int(cols[0]) : int(cols[-1]) + 1]
    torch.testing.assert_close(box, img.mean((1, 2))[:, None, None].expand_as(box))
    torch.testing.assert_close(occlude_rectangle(img, g, probability=0.0), img)
