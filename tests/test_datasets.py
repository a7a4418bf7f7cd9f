"""Benchmark readers on tiny fake data sets written in each standard layout."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from PIL import Image

from midas_loss.datasets import (
    DATASETS,
    ENV_VARS,
    ETH3D,
    KITTI2012,
    KITTI2015,
    Middlebury,
    dataset_names,
    get_dataset,
    halve_block_mean,
    halve_disparity,
)
from midas_loss.io.images import write_kitti_disparity
from midas_loss.io.pfm import write_pfm

H, W = 32, 64
PAIRS = 3


# --------------------------------------------------------------------------- fake data


def fake_gt(i: int, h: int = H, w: int = W) -> np.ndarray:
    """Known disparities, multiples of 0.25 in [2, 11.75] (exact in KITTI's 1/256 steps)."""
    r, c = np.mgrid[:h, :w]
    return (2 + ((3 * r + 5 * c + 7 * i) % 40) / 4).astype(np.float32)


def fake_hole(i: int, h: int = H, w: int = W) -> np.ndarray:
    """Pixels without ground truth."""
    r, c = np.mgrid[:h, :w]
    return (r * c + i) % 7 == 0


def fake_occluded(h: int = H, w: int = W) -> np.ndarray:
    """Pixels with ground truth that are occluded (a left strip)."""
    return np.mgrid[:h, :w][1] < 8


def fake_left(i: int, h: int = H, w: int = W, grey: bool = False) -> np.ndarray:
    """Red channel = 8 * ((r + 2c + i) % 16): the encoding read by the tests' EncodedModel."""
    r, c = np.mgrid[:h, :w]
    code = (8 * ((r + 2 * c + i) % 16)).astype(np.uint8)
    if grey:
        return code
    rng = np.random.default_rng(i)
    im = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    im[..., 0] = code
    return im


def fake_right(i: int, h: int = H, w: int = W, grey: bool = False) -> np.ndarray:
    rng = np.random.default_rng(100 + i)
    return rng.integers(0, 256, (h, w) if grey else (h, w, 3), dtype=np.uint8)


def expected(i: int, region: str, h: int = H, w: int = W) -> tuple[np.ndarray, np.ndarray]:
    """(disparity with NaN holes, valid mask) of fake pair ``i`` for a region."""
    gt = fake_gt(i, h, w)
    hole = fake_hole(i, h, w)
    disp = np.where(hole, np.nan, gt).astype(np.float32)
    valid = ~hole
    if region == "noc":
        valid &= ~fake_occluded(h, w)
    return disp, valid


def make_kitti(base: str, year: int, pairs: int = PAIRS) -> str:
    names = (
        ("image_2", "image_3", "disp_occ_0", "disp_noc_0")
        if year == 2015
        else ("colored_0", "colored_1", "disp_occ", "disp_noc")
    )
    root = os.path.join(base, f"kitti{year}")
    dirs = [os.path.join(root, "training", n) for n in names]
    for d in dirs:
        os.makedirs(d)
    for i in range(pairs):
        n = f"{i:06d}_10.png"
        Image.fromarray(fake_left(i)).save(os.path.join(dirs[0], n))
        Image.fromarray(fake_right(i)).save(os.path.join(dirs[1], n))
        # a second frame without ground truth, which must be ignored
        Image.fromarray(fake_right(i)).save(os.path.join(dirs[0], f"{i:06d}_11.png"))
        occ, _ = expected(i, "occ")
        noc = np.where(fake_occluded(), np.nan, occ)
        write_kitti_disparity(os.path.join(dirs[2], n), occ)
        write_kitti_disparity(os.path.join(dirs[3], n), noc)
    return root


def _scene(folder: str, gt_folder: str, i: int, h: int, w: int, grey: bool) -> None:
    os.makedirs(folder, exist_ok=True)
    os.makedirs(gt_folder, exist_ok=True)
    Image.fromarray(fake_left(i, h, w, grey)).save(os.path.join(folder, "im0.png"))
    Image.fromarray(fake_right(i, h, w, grey)).save(os.path.join(folder, "im1.png"))
    gt = np.where(fake_hole(i, h, w), np.inf, fake_gt(i, h, w)).astype(np.float32)
    write_pfm(os.path.join(gt_folder, "disp0GT.pfm"), gt)
    mask = np.full((h, w), 255, np.uint8)
    mask[fake_occluded(h, w)] = 128
    mask[fake_hole(i, h, w)] = 0
    Image.fromarray(mask).save(os.path.join(gt_folder, "mask0nocc.png"))


def make_middlebury(base: str, pairs: int = PAIRS, resolution: str = "H") -> str:
    root = os.path.join(base, "MiddEval3")
    scale = {"H": 1, "F": 2, "Q": 1}[resolution]
    for i in range(pairs):
        d = os.path.join(root, f"training{resolution}", f"Scene{i}")
        _scene(d, d, i, H * scale, W * scale, grey=False)
    return root


def make_eth3d(base: str, pairs: int = PAIRS, merged: bool = False) -> str:
    root = os.path.join(base, "eth3d")
    for i in range(pairs):
        name = f"scene_{i}"
        if merged:
            d = os.path.join(root, name)
            _scene(d, d, i, H, W, grey=True)
        else:
            _scene(
                os.path.join(root, "two_view_training", name),
                os.path.join(root, "two_view_training_gt", name),
                i,
                H,
                W,
                grey=True,
            )
    return root


MAKERS = {
    "kitti2015": lambda base: make_kitti(base, 2015),
    "kitti2012": lambda base: make_kitti(base, 2012),
    "middlebury": make_middlebury,
    "eth3d": make_eth3d,
}


def make_all(base: str) -> dict[str, str]:
    """All four fake benchmarks under ``base``; returns their roots."""
    return {name: make(str(base)) for name, make in MAKERS.items()}


# --------------------------------------------------------------------------- reading


@pytest.mark.parametrize("name", list(MAKERS))
@pytest.mark.parametrize("region", [None, "occ", "noc"])
def test_reader_reads_layout(tmp_path, name, region):
    root = MAKERS[name](str(tmp_path))
    ds = get_dataset(name, root, region=region)
    want_region = region or DATASETS[name].default_region
    assert ds.region == want_region
    assert len(ds) == PAIRS
    for i in range(PAIRS):
        s = ds[i]
        assert s.left.shape == (H, W, 3) and s.left.dtype == np.uint8
        assert s.right.shape == (H, W, 3) and s.right.dtype == np.uint8
        assert s.disp.shape == (H, W) and s.disp.dtype == np.float32
        disp, valid = expected(i, want_region)
        # every pixel with GT reads back exactly; the rest is NaN
        np.testing.assert_array_equal(
            np.isnan(s.disp),
            ~np.isfinite(disp)
            | (fake_occluded() if (name.startswith("kitti") and want_region == "noc") else False),
        )
        np.testing.assert_array_equal(s.disp[valid], disp[valid])
        np.testing.assert_array_equal(s.valid, valid)
        np.testing.assert_array_equal(s.left[..., 0], fake_left(i, grey=True))


def test_names_and_order(tmp_path):
    ds = KITTI2015(make_kitti(str(tmp_path), 2015))
    assert [f.name for f in ds.files] == ["000000_10", "000001_10", "000002_10"]
    assert [f.name for f in Middlebury(make_middlebury(str(tmp_path))).files] == [
        "Scene0",
        "Scene1",
        "Scene2",
    ]


def test_protocol_attributes():
    assert dataset_names() == ["kitti2015", "kitti2012", "middlebury", "eth3d"]
    assert [DATASETS[n].threshold for n in dataset_names()] == [3.0, 3.0, 2.0, 1.0]
    assert [DATASETS[n].default_region for n in dataset_names()] == ["occ", "occ", "noc", "noc"]
    assert [DATASETS[n].reports_d1 for n in dataset_names()] == [True, True, False, False]
    assert ENV_VARS == {
        "kitti2015": "MIDAS_KITTI2015",
        "kitti2012": "MIDAS_KITTI2012",
        "middlebury": "MIDAS_MIDDLEBURY",
        "eth3d": "MIDAS_ETH3D",
    }


def test_kitti_root_may_be_training_folder(tmp_path):
    root = make_kitti(str(tmp_path), 2012)
    ds = KITTI2012(os.path.join(root, "training"))
    assert len(ds) == PAIRS


def test_eth3d_grey_is_three_channels_and_layouts(tmp_path):
    merged = ETH3D(make_eth3d(str(tmp_path / "a"), merged=True))
    split = ETH3D(make_eth3d(str(tmp_path / "b")))
    for ds in (merged, split):
        s = ds[1]
        assert s.left.shape == (H, W, 3)
        np.testing.assert_array_equal(s.left[..., 0], s.left[..., 2])
        np.testing.assert_array_equal(s.left[..., 0], fake_left(1, grey=True))
    root = str(tmp_path / "b" / "eth3d")
    images_only = os.path.join(root, "two_view_training")
    ds = ETH3D(images_only, gt_root=os.path.join(root, "two_view_training_gt"))
    np.testing.assert_array_equal(ds[0].valid, split[0].valid)
    with pytest.raises(
        ValueError,
        match=r"ground-truth disparity file .*scene_0/disp0GT.pfm.*two_view_training_gt archive",
    ):
        ETH3D(images_only)


def test_middlebury_resolution_folders(tmp_path):
    root = make_middlebury(str(tmp_path), resolution="Q")
    assert len(Middlebury(root, resolution="Q")) == PAIRS
    assert len(Middlebury(os.path.join(root, "trainingQ"), resolution="Q")) == PAIRS
    with pytest.raises(ValueError, match=r"trainingH.*MiddEval3 layout"):
        Middlebury(root)
    with pytest.raises(ValueError, match=r"resolution: expected one of"):
        Middlebury(root, resolution="X")
    with pytest.raises(ValueError, match=r"half_from_full.*resolution='H'"):
        Middlebury(root, resolution="F", half_from_full=True)


def test_middlebury_half_from_full(tmp_path):
    root = make_middlebury(str(tmp_path), pairs=1, resolution="F")
    with pytest.raises(ValueError, match=r"only 'trainingF' is there.*half_from_full"):
        Middlebury(root)
    ds = Middlebury(root, half_from_full=True)
    s = ds[0]
    assert s.left.shape == (H, W, 3) and s.disp.shape == (H, W)
    full_gt = np.where(fake_hole(0, 2 * H, 2 * W), np.inf, fake_gt(0, 2 * H, 2 * W))
    full_nocc = ~fake_occluded(2 * H, 2 * W) & ~fake_hole(0, 2 * H, 2 * W)
    left_f = fake_left(0, 2 * H, 2 * W).astype(np.int64)
    for r in range(H):
        for c in range(W):
            block = full_gt[2 * r : 2 * r + 2, 2 * c : 2 * c + 2]
            if np.isfinite(block).all():
                assert s.disp[r, c] == pytest.approx(block.mean() / 2, abs=1e-6)
                assert s.valid[r, c] == bool(full_nocc[2 * r : 2 * r + 2, 2 * c : 2 * c + 2].all())
            else:
                assert np.isnan(s.disp[r, c]) and not s.valid[r, c]
            for ch in range(3):
                blk = left_f[2 * r : 2 * r + 2, 2 * c : 2 * c + 2, ch]
                assert s.left[r, c, ch] == (blk.sum() + 2) // 4
    occ = Middlebury(root, half_from_full=True, region="occ")[0]
    np.testing.assert_array_equal(occ.valid, np.isfinite(s.disp))


def test_halve_block_mean_rounding_and_odd_sizes():
    a = np.array([[0, 1, 9], [1, 1, 9], [7, 7, 7]], dtype=np.uint8)  # odd: last row/col dropped
    np.testing.assert_array_equal(halve_block_mean(a), np.array([[1]], dtype=np.uint8))  # 3/4 -> 1
    b = np.array([[0, 0], [1, 1]], dtype=np.uint8)
    np.testing.assert_array_equal(halve_block_mean(b), [[1]])  # 2/4 = 0.5 rounds up
    c = np.array([[0, 0], [0, 1]], dtype=np.uint8)
    np.testing.assert_array_equal(halve_block_mean(c), [[0]])  # 1/4 rounds down


@pytest.mark.parametrize("max_spread", [None, 1.0])
def test_halve_disparity_rule_and_marker(max_spread):
    rng = np.random.default_rng(3)
    d = rng.uniform(3, 9, size=(7, 9))
    d[0, 0], d[2, 5], d[4, 0], d[6, 6] = np.inf, np.nan, 0.0, -2.0  # all invalid labels
    d[5, 3] += 5  # a depth edge
    out = halve_disparity(torch.from_numpy(d), max_spread=max_spread)
    assert out.shape == (3, 4) and out.dtype == torch.float64
    ref = np.full((3, 4), np.inf)
    for i in range(3):
        for j in range(4):
            blk = d[2 * i : 2 * i + 2, 2 * j : 2 * j + 2]
            if not (np.isfinite(blk) & (blk > 0)).all():
                continue
            if max_spread is not None and blk.max() - blk.min() > max_spread:
                continue
            ref[i, j] = blk.mean() / 2
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-12)
    assert torch.isposinf(out[~torch.isfinite(out)]).all()  # the invalid marker is +inf
    f32 = halve_disparity(torch.from_numpy(d.astype(np.float32)), accumulate=torch.float64)
    assert f32.dtype == torch.float32
    with pytest.raises(ValueError, match="disparity: expected at least 2x2 pixels"):
        halve_disparity(torch.ones(1, 4))
    with pytest.raises(ValueError, match="max_spread"):
        halve_disparity(torch.ones(2, 2), max_spread=-1.0)


# --------------------------------------------------------------------------- roots and errors


def test_root_from_environment(tmp_path, monkeypatch):
    root = make_kitti(str(tmp_path), 2015)
    monkeypatch.setenv("MIDAS_KITTI2015", root)
    assert KITTI2015().root == root
    monkeypatch.delenv("MIDAS_KITTI2015")
    with pytest.raises(
        ValueError, match=r"kitti2015: no root folder.*--kitti2015-root.*MIDAS_KITTI2015"
    ):
        KITTI2015()
    monkeypatch.setenv("MIDAS_ETH3D", str(tmp_path / "nowhere"))
    with pytest.raises(
        ValueError, match=r"eth3d: root folder .*nowhere.*MIDAS_ETH3D.*does not exist"
    ):
        ETH3D()


def test_missing_folder_names_expected_path(tmp_path):
    root = make_kitti(str(tmp_path), 2015)
    os.rename(os.path.join(root, "training", "disp_noc_0"), os.path.join(root, "training", "x"))
    assert len(KITTI2015(root)) == PAIRS  # occ does not need disp_noc_0
    with pytest.raises(
        ValueError,
        match=r"kitti2015: expected the noc disparity 'disp_noc_0' folder .*training/disp_noc_0",
    ):
        KITTI2015(root, region="noc")
    with pytest.raises(ValueError, match=r"expected the 'training' folder"):
        KITTI2015(str(tmp_path))


def test_missing_file_names_file_and_pair(tmp_path):
    root = make_kitti(str(tmp_path), 2015)
    os.remove(os.path.join(root, "training", "image_3", "000001_10.png"))
    with pytest.raises(
        ValueError, match=r"right image file .*image_3/000001_10.png.* for pair '000001_10'"
    ):
        KITTI2015(root)
    mroot = make_middlebury(str(tmp_path))
    os.remove(os.path.join(mroot, "trainingH", "Scene2", "mask0nocc.png"))
    assert len(Middlebury(mroot, region="occ")) == PAIRS
    with pytest.raises(ValueError, match=r"non-occlusion mask file .*Scene2/mask0nocc.png"):
        Middlebury(mroot)


def test_empty_folders(tmp_path):
    os.makedirs(tmp_path / "MiddEval3" / "trainingH")
    with pytest.raises(ValueError, match=r"expected scene folders holding im0.png"):
        Middlebury(str(tmp_path / "MiddEval3"))
    os.makedirs(tmp_path / "eth")
    with pytest.raises(ValueError, match=r"eth3d: expected scene folders"):
        ETH3D(str(tmp_path / "eth"))
    root = make_kitti(str(tmp_path), 2012, pairs=0)
    with pytest.raises(ValueError, match=r"kitti2012: found no stereo pairs"):
        KITTI2012(root)


def test_malformed_files(tmp_path):
    root = make_kitti(str(tmp_path), 2015)
    bad = os.path.join(root, "training", "disp_occ_0", "000000_10.png")
    Image.fromarray(np.zeros((H, W), np.uint8)).save(bad)  # 8-bit: not a KITTI disparity
    ds = KITTI2015(root)
    with pytest.raises(ValueError, match=r"000000_10.png: expected a 16-bit"):
        ds[0]
    Image.fromarray(fake_right(1, H, W - 2)).save(
        os.path.join(root, "training", "image_3", "000001_10.png")
    )
    with pytest.raises(
        ValueError,
        match=r"pair '000001_10': right image has size \(32, 62\), expected the left image size \(32, 64\)",
    ):
        ds[1]
    mroot = make_middlebury(str(tmp_path))
    Image.fromarray(np.zeros((H, W + 1), np.uint8)).save(
        os.path.join(mroot, "trainingH", "Scene1", "mask0nocc.png")
    )
    with pytest.raises(ValueError, match=r"non-occlusion mask has size \(32, 65\)"):
        Middlebury(mroot)[1]
    with open(os.path.join(mroot, "trainingH", "Scene0", "disp0GT.pfm"), "wb") as f:
        f.write(b"P6\n")
    with pytest.raises(ValueError, match=r"disp0GT.pfm: not a PFM file"):
        Middlebury(mroot)[0]


def test_get_dataset_validation(tmp_path):
    with pytest.raises(ValueError, match=r"name: expected one of 'kitti2015'.*got 'kitti'"):
        get_dataset("kitti", str(tmp_path))
    root = make_kitti(str(tmp_path), 2015)
    with pytest.raises(ValueError, match=r"region: expected one of 'occ', 'noc', got 'all'"):
        get_dataset("kitti2015", root, region="all")
    assert "pairs=3" in repr(get_dataset("kitti2015", root))
