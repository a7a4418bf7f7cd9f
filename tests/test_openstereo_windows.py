"""OpenStereo online targets on windows: the members' window is cut around the crop in the data
pipeline (midas_loss.openstereo.online.CleanTwin), by OnlineTarget's rule, and the student's
augmentation is not disturbed."""

from __future__ import annotations

import random

import _openstereo as T
import numpy as np
import pytest
import torch

from midas_loss.openstereo import midas_config
from midas_loss.openstereo.online import (
    CLEAN_LEFT,
    CLEAN_RIGHT,
    WINDOW_KEY,
    CleanTwin,
    check_online_transforms,
    online_note,
    window_crop,
)

H, W, D, MARGIN = 20, 40, 6, 3
CROP = (8, 12)


class StereoColorJitter:
    def __call__(self, s: dict) -> dict:
        f = np.random.uniform(0.5, 0.8)  # noqa: NPY002
        return {**s, "left": s["left"] * f, "right": s["right"] * f}


class RandomCrop:
    """Upstream's draws and slicing: the right image may be cut 2 rows up or down."""

    def __init__(self, size: tuple[int, int] = CROP, y_jitter: bool = True) -> None:
        self.size, self.y_jitter = size, y_jitter

    def __call__(self, s: dict) -> dict:
        ch, cw = self.size
        height, width = s["left"].shape[:2]
        if cw > width or ch > height:
            return s
        n = 2 if (self.y_jitter and np.random.rand() < 0.5) else 0  # noqa: NPY002
        y1 = random.randint(n, height - ch - n)
        x1 = random.randint(0, width - cw)
        y2 = y1 + np.random.randint(-n, n + 1)  # noqa: NPY002
        return {k: v[(y2 if k == "right" else y1) : (y2 if k == "right" else y1) + ch, x1 : x1 + cw] for k, v in s.items()}


class RandomFlip:  # named keys only
    def __call__(self, s: dict) -> dict:
        return {**s, **{k: s[k][::-1] for k in ("left", "right", "disp")}} if np.random.rand() < 0.5 else s  # noqa: NPY002


class TransposeImage:
    def __call__(self, s: dict) -> dict:
        return {**s, "left": s["left"].transpose(2, 0, 1), "right": s["right"].transpose(2, 0, 1)}


class Compose:
    def __init__(self, transforms: list) -> None:
        self.transforms = transforms

    def __call__(self, s: dict) -> dict:
        for t in self.transforms:
            s = t(s)
        return s


def _sample() -> dict:
    return T.coded_sample((H, W))


def test_clean_twin_replays_the_geometry_without_the_jitter() -> None:
    """Without windows: the members' copy is flipped and cropped like the sample, not jittered."""
    img = np.arange(10 * 16 * 3, dtype=np.float32).reshape(10, 16, 3) + 1
    crop = RandomCrop(size=(4, 6), y_jitter=False)
    twin = CleanTwin(Compose([StereoColorJitter(), RandomFlip(), crop]))
    np.random.seed(0)  # noqa: NPY002
    for _ in range(6):
        out = twin({"left": img.copy(), "right": img.copy() + 1, "disp": img[..., 0].copy()})
        ratio = out["left"] / out[CLEAN_LEFT]
        assert np.allclose(ratio, ratio.flat[0]) and 0.5 <= ratio.flat[0] <= 0.8
        assert np.array_equal(out[CLEAN_RIGHT], out[CLEAN_LEFT] + 1) and out["disp"].shape == (4, 6)
    plain = CleanTwin(Compose([crop]))
    assert CLEAN_LEFT not in plain({"left": img, "right": img, "disp": img[..., 0]})


@pytest.mark.parametrize("jitter", [True, False])
def test_window_is_cut_around_the_crop_by_the_online_rule(jitter: bool) -> None:
    inner = Compose([*([StereoColorJitter()] if jitter else []), RandomCrop(), TransposeImage()])
    T.check_window_cut(inner, (H, W), CROP, D, MARGIN, jitter=(0.5, 0.8) if jitter else None)


def test_a_crop_that_does_not_crop_gives_the_whole_image() -> None:
    out = CleanTwin(Compose([RandomCrop(size=(H + 1, W)), TransposeImage()]), (D, MARGIN))(_sample())
    vh, vw, cy, cx = (int(v) for v in out[WINDOW_KEY])
    assert (vh, vw, cy, cx) == (H, W, 0, 0) and out[CLEAN_LEFT].shape == (3, H + 2 * MARGIN, W + D + 2 * MARGIN)
    assert np.array_equal(out[CLEAN_LEFT][:, :H, :W], out["left"])


def test_without_windows_or_crops_the_members_see_the_crop() -> None:
    out = CleanTwin(Compose([RandomCrop(), TransposeImage()]))(_sample())
    assert CLEAN_LEFT not in out and WINDOW_KEY not in out  # nothing to keep: the student's images
    out = CleanTwin(Compose([StereoColorJitter(), TransposeImage()]), (D, MARGIN))(_sample())
    assert WINDOW_KEY not in out and out[CLEAN_LEFT].shape == (3, H, W)


def test_a_crop_whose_draws_depend_on_the_values_is_refused() -> None:
    class RandomCrop:
        def __call__(self, s: dict) -> dict:
            if s["left"].shape[-1] == 3:
                np.random.rand()  # noqa: NPY002
            return {k: v[1:5, 2:8] for k, v in s.items()}

    with pytest.raises(RuntimeError, match=r"MIDAS.ONLINE_WINDOWS: RandomCrop drew other random numbers .* "
                                           r"set MIDAS.ONLINE_WINDOWS: false"):
        CleanTwin(Compose([RandomCrop()]), (D, MARGIN))(_sample())


def test_the_crop_must_be_the_last_geometric_transform() -> None:
    assert window_crop(["StereoColorJitter", "RandomScale", "RandomCrop", "TransposeImage", "ToTensor"]) == 2
    assert window_crop(["RandomFlip", "TransposeImage"]) is None and window_crop([]) is None
    assert window_crop(["RightBottomCrop"]) == 0
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_WINDOWS: expected the crop \(one of RandomCrop, "
                                         r"RightBottomCrop\) .* got RandomFlip after RandomCrop; set "
                                         r"MIDAS.ONLINE_WINDOWS: false"):
        check_online_transforms(["RandomCrop", "RandomFlip"], windows=True)
    check_online_transforms(["RandomCrop", "RandomFlip"], windows=False)
    with pytest.raises(ValueError, match=r"got CropOrPad;"):
        window_crop(["CropOrPad", "ToTensor"])


def test_config_and_start_up_note() -> None:
    cfg = midas_config({"ONLINE_ENSEMBLE": "e.py:m"})
    assert cfg is not None and (cfg.online_windows, cfg.online_margin, cfg.online_target_batch) == (True, 16, None)
    cfg = midas_config({"ONLINE_ENSEMBLE": "e.py:m", "ONLINE_TARGET_BATCH": 2})
    assert cfg is not None and cfg.online_target_batch == 2
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_TARGET_BATCH"):
        midas_config({"ONLINE_ENSEMBLE": "e.py:m", "ONLINE_TARGET_BATCH": 0})
    cfg = midas_config({"ONLINE_ENSEMBLE": "e.py:m", "online_windows": False, "ONLINE_MARGIN": 0})
    assert cfg is not None and (cfg.online_windows, cfg.online_margin) == (False, 0)
    with pytest.raises(TypeError, match=r"MIDAS.ONLINE_WINDOWS: expected true or false, got 'yes'"):
        midas_config({"ONLINE_ENSEMBLE": "e.py:m", "ONLINE_WINDOWS": "yes"})
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_MARGIN"):
        midas_config({"ONLINE_ENSEMBLE": "e.py:m", "ONLINE_MARGIN": -1})
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_MARGIN: expected only with MIDAS.ONLINE_ENSEMBLE"):
        midas_config({"CACHE_DIR": "/c", "ONLINE_MARGIN": 4})
    names = ["RandomCrop", "TransposeImage"]
    assert "on a window around the RandomCrop (D more on the left, 16 px margin" in online_note(names, "s", 16)
    assert "on the crop itself (MIDAS.ONLINE_WINDOWS: false)" in online_note(names, "s", None)
    assert "on the images as they are (no crop)" in online_note(["TransposeImage"], "s", 16)
    assert "on the images as they are (no crop)" in online_note(["RandomFlip"], "s", None)


def test_online_targets_cut_each_samples_window(monkeypatch: pytest.MonkeyPatch) -> None:
    """OnlineTargets hands OnlineTarget each sample's valid window and its crop in it."""
    from midas_loss.openstereo.online import OnlineTargets

    seen: list = []

    class Fake:
        def __call__(self, left, right, disp, crops=None):
            seen.append(([tuple(x.shape) for x in left], [tuple(x.shape) for x in right], crops))
            return torch.zeros(disp.shape[0], 1, 3, *disp.shape[1:])

    cfg = midas_config({"ONLINE_ENSEMBLE": "e.py:m"})
    assert cfg is not None
    targets = OnlineTargets.__new__(OnlineTargets)
    targets.config, targets.online = cfg, Fake()
    from midas_loss import MidasTarget

    targets.target = MidasTarget()
    targets.scale, targets.shift = torch.ones(1, 3, 1, 1), torch.zeros(1, 3, 1, 1)
    batch = {"left": torch.zeros(2, 3, 4, 6), "right": torch.zeros(2, 3, 4, 6), "disp": torch.zeros(2, 4, 6),
             CLEAN_LEFT: torch.zeros(2, 3, 10, 18), CLEAN_RIGHT: torch.zeros(2, 3, 10, 18),
             WINDOW_KEY: torch.tensor([[10, 18, 3, 9], [7, 12, 0, 6]])}
    assert targets(batch).shape == (2, 1, 3, 4, 6)
    assert seen == [([(3, 10, 18), (3, 7, 12)], [(3, 10, 18), (3, 7, 12)], [(3, 9, 4, 6), (0, 6, 4, 6)])]
