"""midas_loss.openstereo's online targets (``MIDAS: ONLINE_ENSEMBLE``) against the fake
OpenStereo tree: a training step, the members' un-jittered window around the crop, the target
equal to OnlineTarget's on the full images, and the start-up refusals."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import _openstereo as T
import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from midas_loss import OnlineTarget
from midas_loss.openstereo import TARGET_KEY
from midas_loss.openstereo.online import CLEAN_LEFT, CLEAN_RIGHT, WINDOW_KEY
from midas_loss.openstereo.train import prepare

D = 8
CROP = (16, 32)
JITTER = [{"NAME": "StereoColorJitter", "BRIGHTNESS": [0.5, 0.8]}, {"NAME": "RandomErase", "PROB": 1.0},
          {"NAME": "RandomFlip", "PROB": 1.0}]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return T.fake_data(tmp_path_factory.mktemp("fake_os_online"), D)


@pytest.fixture()
def tree() -> Iterator[Path]:
    yield from T.fake_tree()


def _step(data: dict[str, Path], tmp: Path, midas: dict[str, Any], *, jitter: bool = False,
          dataset: str = "SceneFlowDataset") -> tuple[Any, dict, Any]:
    """One training step of PSMNet with online targets: (trainer, batch, loss)."""
    spec = T.fake_ensemble(data, tmp, D)
    cfg = T.write_config(tmp / "online.yaml", "PSMNet", data["root"], max_disp=D, crop=CROP,
                         midas={"ONLINE_ENSEMBLE": spec, **midas})
    c = yaml.safe_load(cfg.read_text())
    if jitter:  # upstream's order: photometric and geometric transforms on the full image, then the crop
        c["DATA_CONFIG"]["DATA_TRANSFORM"]["TRAINING"][:0] = JITTER
    c["DATA_CONFIG"]["DATA_INFOS"][0]["DATASET"] = dataset
    cfg.write_text(yaml.safe_dump(c))
    prepare(str(T.FAKE_TREE), str(cfg), force=True, cpu=True, data_paths={"SceneFlowDataset": str(data["root"])})
    trainer, cfgs = T.build_trainer(cfg, data["root"])
    assert set(trainer.model.state_dict()) == set(type(trainer.model)(cfgs.MODEL).state_dict())  # members not in it
    online = trainer.model.get_loss.online
    seen = T.spy_losses(trainer)
    before = [p.detach().clone() for p in trainer.model.parameters()]
    trainer.train(0)
    (batch, loss), = seen
    assert TARGET_KEY not in batch and torch.isfinite(loss) and float(loss) > 0
    assert any(not torch.equal(a, p) for a, p in zip(before, trainer.model.parameters(), strict=True))
    assert all(p.grad is None and not p.requires_grad for m in online.online.members for p in m.parameters())
    return trainer, batch, online


def _same(a: torch.Tensor, b: torch.Tensor) -> None:
    k = min(a.shape[1], b.shape[1])
    assert torch.equal(a[:, :k], b[:, :k]) and not a[:, k:, 0].any() and not b[:, k:, 0].any()


def test_training_step_with_jitter_flip_and_windows(tree: Path, data: dict[str, Path], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    _, batch, online = _step(data, tmp_path, {}, jitter=True)
    note = capsys.readouterr().out
    assert "geometric transforms allowed (RandomCrop, RandomFlip)" in note
    assert "members see un-jittered copies (before StereoColorJitter, RandomErase)" in note
    assert "on a window around the RandomCrop (D more on the left, 16 px margin" in note
    h, w = CROP
    assert batch[CLEAN_LEFT].shape == (2, 3, h + 32, w + D + 32) and batch[WINDOW_KEY].shape == (2, 4)
    # the members' window holds the un-jittered crop: flipped and cropped like the jittered left,
    # one brightness factor per sample apart (ImageNet-normalised in this config)
    mean, std = torch.tensor(T.IMAGENET["MEAN"]).view(3, 1, 1), torch.tensor(T.IMAGENET["STD"]).view(3, 1, 1)
    for i, (vh, vw, cy, cx) in enumerate(batch[WINDOW_KEY].tolist()):
        assert (vh, vw) == (24, 48)  # the images are smaller than the window: all of them
        raw_j = batch["left"][i] * std + mean
        raw_c = batch[CLEAN_LEFT][i, :, cy : cy + h, cx : cx + w] * std + mean
        ratio = raw_j[raw_c > 0.05] / raw_c[raw_c > 0.05]
        assert 0.5 <= float(ratio.mean()) <= 0.8 and float(ratio.std()) < 1e-4
    # the target is OnlineTarget's on each sample's window (identity input map here)
    where = batch[WINDOW_KEY].tolist()
    want = OnlineTarget(list(online.online.members), num_bins=D, target=online.online.target)(
        [batch[CLEAN_LEFT][i, :, :vh, :vw] for i, (vh, vw, _, _) in enumerate(where)],
        [batch[CLEAN_RIGHT][i, :, :vh, :vw] for i, (vh, vw, _, _) in enumerate(where)],
        batch["disp"], [(cy, cx, h, w) for _, _, cy, cx in where])
    got = online(batch)
    assert got.shape[0] == 2 and got.shape[2:] == (3, h, w)
    _same(got, want)


def _full_images(root: Path, names: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """The un-cropped pairs of the batch, ImageNet-normalised as the config does."""
    mean, std = torch.tensor(T.IMAGENET["MEAN"]).view(3, 1, 1), torch.tensor(T.IMAGENET["STD"]).view(3, 1, 1)
    out = []
    for side in ("left", "right"):
        ims = [np.array(Image.open(str(n).replace("left.png", f"{side}.png")).convert("RGB"), np.float32) for n in names]
        out.append(torch.stack([(torch.from_numpy(i.transpose(2, 0, 1).copy()) / 255.0 - mean) / std for i in ims]))
    return out[0], out[1]


def _locate(full: torch.Tensor, crop: torch.Tensor) -> tuple[int, int]:
    h, w = crop.shape[-2:]
    hits = [(y, x) for y in range(full.shape[-2] - h + 1) for x in range(full.shape[-1] - w + 1)
            if torch.equal(full[:, y : y + h, x : x + w], crop)]
    assert len(hits) == 1, hits
    return hits[0]


@pytest.mark.parametrize(("windows", "dataset"), [(True, "SceneFlowDataset"), (False, "SceneFlowDataset"),
                                                 (True, "KittiDataset")])
def test_online_target_is_the_full_image_rule_on_the_crop(tree: Path, data: dict[str, Path], tmp_path: Path,
                                                          windows: bool, dataset: str) -> None:
    """The plug-in's target equals OnlineTarget's on the un-cropped images and the crop the
    pipeline took (with windows), or on the crop itself (ONLINE_WINDOWS: false), for
    SceneFlow and for another data set (online targets need no cache)."""
    midas = {"ONLINE_MARGIN": 4, "ONLINE_TARGET_BATCH": 1} if windows else {"ONLINE_WINDOWS": False}
    _, batch, online = _step(data, tmp_path, midas, dataset=dataset)
    assert online.online.target_batch_size == (1 if windows else None)  # one target call per sample
    assert (WINDOW_KEY in batch) == windows and (CLEAN_LEFT in batch) == windows  # no jitter: no copy without windows
    left, right = _full_images(data["root"], list(batch["name"]))
    crops = [(*_locate(left[i], batch["left"][i]), *CROP) for i in range(2)]
    assert len(set(crops)) == 2  # two samples, two places
    scale, shift = online.scale, online.shift
    members = list(online.online.members)
    if windows:
        want = OnlineTarget(members, num_bins=D, margin=4, target=online.online.target, windows="clipped")(
            left * scale + shift, right * scale + shift, batch["disp"], crops)  # the plug-in cuts clipped windows
        # the window is the rule's: the crop 4 px inside it where the image allows, D more on the left
        for (vh, _, cy, cx), (y, x, _, _) in zip(batch[WINDOW_KEY].tolist(), crops, strict=True):
            assert (cy, cx) == (min(y, 4), min(x, D + 4)) and vh == min(24, y + 20) - max(0, y - 4)
    else:
        want = OnlineTarget(members, num_bins=D, target=online.online.target)(
            batch["left"] * scale + shift, batch["right"] * scale + shift, batch["disp"])
    _same(online(batch), want)
    if windows:  # and differs from the members on the crop alone
        alone = OnlineTarget(members, num_bins=D, target=online.online.target)(
            batch["left"] * scale + shift, batch["right"] * scale + shift, batch["disp"])
        assert not torch.equal(online(batch)[:, : alone.shape[1]], alone)


def test_online_refusals(tree: Path, data: dict[str, Path], tmp_path: Path) -> None:
    wrong = tmp_path / "wrong_d.py"
    wrong.write_text(
        "import torch\nfrom torch import nn\n"
        "class M(nn.Module):\n    def forward(self, left, right):\n"
        "        return torch.softmax(torch.zeros(left.shape[0], 4, *left.shape[2:]), 1)\n"
        "def members():\n    return [M()]\n"
    )
    spec = f"{wrong}:members"
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_ENSEMBLE: expected members with D = MODEL.MAX_DISP = 8 "
                                         r"bins, .*wrong_d.py:members gives 4"):
        T.fake_trainer(data, "GwcNet", {"ONLINE_ENSEMBLE": spec}, max_disp=D)
    T.use_tree(T.FAKE_TREE)
    with pytest.raises(ValueError, match=r"with MIDAS.ONLINE_ENSEMBLE, got unknown \['Mystery'\]"):
        T.fake_trainer(data, "GwcNet", {"ONLINE_ENSEMBLE": spec}, max_disp=D, extra_train=[{"NAME": "Mystery"}])
    T.use_tree(T.FAKE_TREE)
    with pytest.raises(ValueError, match=r"MIDAS: expected one of CACHE_DIR .* and ONLINE_ENSEMBLE .*got both"):
        T.fake_trainer(data, "GwcNet", {"ONLINE_ENSEMBLE": spec, "CACHE_DIR": str(data["cache"])}, max_disp=D)
    T.use_tree(T.FAKE_TREE)
    cfg = T.write_config(tmp_path / "kitti.yaml", "GwcNet", data["root"], max_disp=D,
                         midas={"CACHE_DIR": str(data["cache"])})
    c = yaml.safe_load(cfg.read_text())
    c["DATA_CONFIG"]["DATA_INFOS"][0]["DATASET"] = "KittiDataset"
    cfg.write_text(yaml.safe_dump(c))
    with pytest.raises(ValueError, match=r"MIDAS.CACHE_DIR: expected DATA_CONFIG.DATA_INFOS of SceneFlowDataset "
                                         r"only .* got \['KittiDataset'\]; build the targets .* MIDAS.ONLINE_ENSEMBLE"):
        prepare(str(T.FAKE_TREE), str(cfg), force=True, cpu=True)
    T.use_tree(T.FAKE_TREE)
    flip_after = [{"NAME": "RandomFlip", "PROB": 0.5}]  # after the crop: the window cannot follow
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_WINDOWS: expected the crop .* got RandomFlip after "
                                         r"RandomCrop; set MIDAS.ONLINE_WINDOWS: false"):
        T.fake_trainer(data, "GwcNet", {"ONLINE_ENSEMBLE": spec}, max_disp=D, extra_train=flip_after)
    T.use_tree(T.FAKE_TREE)
    with pytest.raises(ValueError, match=r"expected members with D = MODEL.MAX_DISP = 8"):  # past the window check
        T.fake_trainer(data, "GwcNet", {"ONLINE_ENSEMBLE": spec, "ONLINE_WINDOWS": False}, max_disp=D,
                       extra_train=flip_after)
