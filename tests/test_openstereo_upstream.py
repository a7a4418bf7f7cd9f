"""Opt-in: midas_loss.openstereo against a real OpenStereo checkout at the pinned commit.

Set ``MIDAS_OPENSTEREO`` to a checkout of XiandaGuo/OpenStereo at
23d71c92e33ad1f80dfc42bf29f5c6a914d38769 and run in a venv where it imports on the CPU
(``scripts/openstereo_venv.sh`` builds one: torch 2.14.1, torchvision 0.29.1, OpenStereo's
requirements)::

    MIDAS_OPENSTEREO=/src/OpenStereo /tmp/os-venv/bin/python -m pytest tests/test_openstereo_upstream.py

For each supported model, on the CPU with tiny inputs and OpenStereo's own SceneFlow config
(shrunk), one training step with ``MIDAS:`` and one without; without it the loss must equal
the model's own ``get_loss`` on the same weights and batch. Then a 2-process gloo DDP run of
one step through ``torchrun -m midas_loss.openstereo.train``. Skipped without the variable.
"""

from __future__ import annotations

import importlib
import logging
import os
import subprocess
import sys
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import _openstereo as T
import pytest
import torch
import yaml

from midas_loss.openstereo import PINNED_COMMIT, TARGET_KEY, check_checkout
from midas_loss.openstereo.train import prepare

CHECKOUT = os.environ.get("MIDAS_OPENSTEREO")
pytestmark = pytest.mark.skipif(not CHECKOUT, reason="set MIDAS_OPENSTEREO to an OpenStereo checkout")

#: name -> (upstream config, image size, crop, MAX_DISP, batch)
CASES: dict[str, tuple[str, tuple[int, int], tuple[int, int], int, int]] = {
    "PSMNet": ("cfgs/psmnet/psmnet_sceneflow.yaml", (264, 520), (256, 512), 16, 1),  # SPP pools 64x64 at 1/4
    "GwcNet": ("cfgs/gwcnet/gwcnet_sceneflow.yaml", (72, 136), (64, 128), 32, 2),
    "MSNet2D": ("cfgs/msnet/msnet2d_sceneflow.yaml", (72, 264), (64, 256), 32, 2),  # 48 shifts at 1/4
    "MSNet3D": ("cfgs/msnet/msnet3d_sceneflow.yaml", (72, 136), (64, 128), 32, 2),
    "IGEV": ("cfgs/igev/igev_sceneflow_amp.yaml", (72, 136), (64, 128), 32, 2),
}


@pytest.fixture(scope="module")
def checkout() -> Path:
    root = Path(CHECKOUT or "").resolve()
    assert check_checkout(root) == PINNED_COMMIT
    return root


@pytest.fixture()
def tree(checkout: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    T.use_tree(checkout)
    monkeypatch.chdir(checkout)
    import timm

    real = timm.create_model  # IGEV asks for ImageNet weights from a hub: none offline
    monkeypatch.setattr(timm, "create_model", lambda *a, **k: real(*a, **{**k, "pretrained": False}))
    yield checkout
    T.leave_tree(checkout)


def _config(checkout: Path, tmp: Path, name: str, root: Path, midas: dict[str, Any] | None) -> Path:
    src, _, crop, max_disp, batch = CASES[name]
    cfg = yaml.safe_load((checkout / src).read_text())
    info = cfg["DATA_CONFIG"]["DATA_INFOS"][0]
    info["DATA_SPLIT"] = {k: str(root / T.SPLIT) for k in ("TRAINING", "EVALUATING", "TESTING")}
    tr = cfg["DATA_CONFIG"]["DATA_TRANSFORM"]
    for t in tr["TRAINING"]:
        if t["NAME"] == "RandomCrop":
            t["SIZE"] = list(crop)
    tr["EVALUATING"] = [{"NAME": "RandomCrop", "SIZE": list(crop)}, *[t for t in tr["TRAINING"] if t["NAME"] != "RandomCrop"]]
    cfg["MODEL"]["MAX_DISP"] = max_disp
    cfg["EVALUATOR"]["MAX_DISP"] = max_disp
    cfg["EVALUATOR"]["BATCH_SIZE_PER_GPU"] = 1
    if name == "IGEV":
        cfg["MODEL"]["TRAIN_ITERS"] = cfg["MODEL"]["VALID_ITERS"] = 2
    opt = cfg["OPTIMIZATION"]
    opt.update(BATCH_SIZE_PER_GPU=batch, SYNC_BN=False, AMP=False, NUM_EPOCHS=1, MAX_ITER=1)
    cfg["TRAINER"].update(TRAIN_VISUALIZATION=False, EVAL_VISUALIZATION=False, LOGGER_ITER_INTERVAL=1)
    if midas is not None:
        cfg["MIDAS"] = midas
    out = tmp / f"{name}_{'midas' if midas else 'upstream'}.yaml"
    out.write_text(yaml.safe_dump(cfg))
    return out


def _data(tmp: Path, name: str) -> tuple[Path, Path]:
    _, size, _, max_disp, _ = CASES[name]
    root = tmp / "SceneFlow"
    lines = T.write_sceneflow(root, n=2, size=size, shift=2)
    T.write_cache(tmp / "cache", root, lines, max_disp)
    return root, tmp / "cache"


def _trainer(checkout: Path, cfg: Path, root: Path) -> Any:
    prepare(str(checkout), str(cfg), cpu=True, data_paths={"SceneFlowDataset": str(root)})
    from easydict import EasyDict
    from stereo.modeling import build_trainer
    from stereo.utils import common_utils

    cfgs = EasyDict(common_utils.config_loader(str(cfg)))
    for info in cfgs.DATA_CONFIG.DATA_INFOS:
        info.DATA_PATH = str(root)
    args = types.SimpleNamespace(dist_mode=False, workers=0, pin_memory=False, run_mode="train")
    return build_trainer(args, cfgs, 0, 0, logging.getLogger("openstereo"), None)


def _step(trainer: Any) -> tuple[dict, torch.Tensor]:
    import tqdm

    model = trainer.model
    real, seen = model.get_loss, []

    def spy(preds: dict, data: dict) -> Any:
        loss, info = real(preds, data)
        seen.append(({k: v.detach().clone() if torch.is_tensor(v) else v for k, v in data.items()}, loss.detach()))
        return loss, info

    model.get_loss = spy
    trainer.train(0, tqdm.trange(0, 1, disable=True))
    (batch, loss), = seen
    return batch, loss


def _upstream(trainer: Any, name: str, state: dict, batch: dict) -> tuple[float, set[str]]:
    """Upstream's own model and get_loss on ``state`` and ``batch``: the loss and the
    parameters left without a gradient."""
    import importlib

    from stereo.utils.common_utils import freeze_bn

    from midas_loss.openstereo.models import MODELS

    net = importlib.import_module(MODELS[name].trainer_module).__all__[name](trainer.cfgs.MODEL)
    net.load_state_dict(state)
    net.train()
    if trainer.cfgs.OPTIMIZATION.get("FREEZE_BN", False):
        freeze_bn(net)  # as TrainerTemplate.train does
    data = {k: v for k, v in batch.items() if k != TARGET_KEY}
    loss, _ = net.get_loss(net(dict(data)), data)
    loss.backward()
    return float(loss.detach()), {n for n, p in net.named_parameters() if p.requires_grad and p.grad is None}


@pytest.mark.parametrize("name", list(CASES))
def test_one_step_with_midas(tree: Path, tmp_path: Path, name: str) -> None:
    root, cache = _data(tmp_path, name)
    trainer = _trainer(tree, _config(tree, tmp_path, name, root, {"CACHE_DIR": str(cache)}), root)
    assert type(trainer).__name__.startswith("Midas")
    state = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    batch, loss = _step(trainer)
    assert torch.isfinite(loss) and float(loss) > 0
    torch.testing.assert_close(batch[TARGET_KEY][:, 0, 1], batch["disp"], atol=0.01, rtol=0)  # aligned crops
    params = dict(trainer.model.named_parameters())
    assert all(torch.isfinite(p.grad).all() for p in params.values() if p.grad is not None)
    # every parameter upstream's loss reaches gets a gradient (DDP without unused parameters)
    _, unused = _upstream(trainer, name, state, batch)
    assert {n for n, p in params.items() if p.requires_grad and p.grad is None} == unused


@pytest.mark.parametrize("name", list(CASES))
def test_one_step_without_midas_is_upstream(tree: Path, tmp_path: Path, name: str) -> None:
    root, _ = _data(tmp_path, name)
    trainer = _trainer(tree, _config(tree, tmp_path, name, root, None), root)
    base = type(trainer).midas_base  # only the CPU placement is ours
    assert base.__module__ == importlib.import_module("midas_loss.openstereo.models").MODELS[name].trainer_module
    state = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    batch, loss = _step(trainer)
    assert TARGET_KEY not in batch
    ref, _ = _upstream(trainer, name, state, batch)
    assert float(loss) == pytest.approx(ref, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("targets", ["cache", "online"])
def test_two_process_gloo_ddp_step(tree: Path, tmp_path: Path, targets: str) -> None:
    """Online: every rank loads the members itself (weights_only) and builds its targets."""
    checkout = tree
    root, cache = _data(tmp_path, "GwcNet")
    midas = ({"CACHE_DIR": str(cache)} if targets == "cache"
             else {"ONLINE_ENSEMBLE": f"{_online_ensemble(tree, tmp_path)}:members"})
    cfg = _config(checkout, tmp_path, "GwcNet", root, {**midas, "ESTIMATOR": "dme"})
    data = yaml.safe_load(cfg.read_text())
    data["OPTIMIZATION"]["BATCH_SIZE_PER_GPU"] = 1
    cfg.write_text(yaml.safe_dump(data))
    repo = str(Path(__file__).resolve().parent.parent)
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "midas_loss.openstereo.train", "--dist_mode", "--midas_cpu",
         "--midas_data_path", f"SceneFlowDataset={root}", "--cfg_file", str(cfg),
         # extra_tag debug: tools/train.py's "already an exp with this name" check races
         # between ranks (rank 0 creates the folder the other rank then finds)
         "--save_root_dir", str(tmp_path / "out"), "--extra_tag", "debug", "--workers", "0"],
        cwd=checkout, capture_output=True, text=True, timeout=900,
        env={**T.env_with_path(repo), "OMP_NUM_THREADS": "1"},
    )
    log = proc.stdout[-4000:] + proc.stderr[-4000:]
    assert proc.returncode == 0, log
    registered = next(line for line in proc.stdout.splitlines() if "registered" in line)
    assert "stereo.modeling:GwcNet" in registered and "stereo.datasets:SceneFlowDataset" in registered, log
    ckpts = list((tmp_path / "out").rglob("checkpoint_epoch_0.pth"))
    assert len(ckpts) == 1, log
    logs = "".join(p.read_text() for p in (tmp_path / "out").rglob("train_*.log"))
    assert "Loss:" in logs and "metrics" in logs, logs[-3000:]


def _online_ensemble(tree: Path, tmp_path: Path) -> str:
    """A spec file of two GwcNet members (random weights) saved as checkpoints, which
    ``member(...)`` loads with weights_only=True."""
    from easydict import EasyDict
    from stereo.utils import common_utils

    from midas_loss.openstereo import member
    from midas_loss.openstereo.models import MODELS

    src, _, _, max_disp, _ = CASES["GwcNet"]
    m_cfg = tmp_path / "member.yaml"
    base = yaml.safe_load((tree / src).read_text())
    base["MODEL"]["MAX_DISP"] = max_disp
    m_cfg.write_text(yaml.safe_dump(base))
    member(str(m_cfg), None, repo=str(tree))  # imports the model module (stand-ins included)
    net_cls = importlib.import_module(MODELS["GwcNet"].trainer_module).__all__["GwcNet"]
    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        net = net_cls(EasyDict(common_utils.config_loader(str(m_cfg))).MODEL)
        torch.save({"model_state": net.state_dict()}, tmp_path / f"m{seed}.pth")
        paths.append(str(tmp_path / f"m{seed}.pth"))
    ens = tmp_path / "ensemble.py"
    ens.write_text("from midas_loss.openstereo import member\n"
                   f"def members():\n    return [member({str(m_cfg)!r}, p, repo={str(tree)!r}) for p in {paths!r}]\n")
    return str(ens)


@pytest.mark.parametrize("windows", [True, False])
def test_one_step_with_online_targets(tree: Path, tmp_path: Path, windows: bool) -> None:
    """GwcNet trained against targets built in the step by two GwcNet members (random weights,
    loaded from checkpoints with weights_only=True), with upstream's StereoColorJitter,
    RandomErase and RandomScale before the crop and Y_JITTER in it: refused with a cache, allowed
    online; the members see the un-jittered copy, on a window around the crop or on the crop."""
    from midas_loss.openstereo.online import CLEAN_LEFT, CLEAN_RIGHT, WINDOW_KEY

    root, _ = _data(tmp_path, "GwcNet")
    max_disp = CASES["GwcNet"][3]
    ens = _online_ensemble(tree, tmp_path)
    cfg = _config(tree, tmp_path, "GwcNet", root, {"ONLINE_ENSEMBLE": f"{ens}:members", "ONLINE_WINDOWS": windows})
    data = yaml.safe_load(cfg.read_text())
    data["DATA_CONFIG"]["DATA_TRANSFORM"]["TRAINING"][:0] = [
        {"NAME": "StereoColorJitter", "BRIGHTNESS": [0.6, 1.4], "CONTRAST": [0.6, 1.4], "SATURATION": [0, 1.4],
         "HUE": 0.5, "ASYMMETRIC_PROB": 0.2},
        {"NAME": "RandomErase", "PROB": 0.5, "MAX_TIME": 2, "BOUNDS": [10, 20]},
        {"NAME": "RandomScale", "SIZE": list(CASES["GwcNet"][2]), "MIN_SCALE": 0.0, "MAX_SCALE": 0.3,
         "SCALE_PROB": 1.0, "STRETCH_PROB": 0.0},
    ]
    for t in data["DATA_CONFIG"]["DATA_TRANSFORM"]["TRAINING"]:
        if t["NAME"] == "RandomCrop":
            t["Y_JITTER"] = True  # the right image's row shift, which the window follows
    cfg.write_text(yaml.safe_dump(data))
    trainer = _trainer(tree, cfg, root)
    online = trainer.model.get_loss.online  # _step replaces get_loss by a spy
    batch, loss = _step(trainer)
    assert TARGET_KEY not in batch and torch.isfinite(loss) and float(loss) > 0
    if windows:  # the members' window: D more on the left and 16 px all round, zero-padded
        b, c, h, w = batch["left"].shape
        assert batch[CLEAN_LEFT].shape == batch[CLEAN_RIGHT].shape == (b, c, h + 2 * 16, w + max_disp + 2 * 16)
        assert batch[WINDOW_KEY].shape == (b, 4)
    else:
        assert WINDOW_KEY not in batch
        assert batch[CLEAN_LEFT].shape == batch["left"].shape and batch[CLEAN_RIGHT].shape == batch["right"].shape
    target = online(batch)
    assert target.shape[0] == 2 and target.shape[2:] == (3, *batch["disp"].shape[-2:])
    assert all(torch.isfinite(p.grad).all() for p in trainer.model.parameters() if p.grad is not None)


@pytest.mark.parametrize("target", ["adl", "kd", "average", "entropy", "confidence"])
def test_one_step_with_a_baseline(tree: Path, tmp_path: Path, target: str) -> None:
    """MIDAS.TARGET's baselines on upstream's GwcNet, with upstream's RandomScale before the crop
    and Y_JITTER in it: ADL built from the crop's label in the loss (no cache, no members,
    upstream's data set; every parameter upstream's loss reaches gets a gradient), or a dense
    distillation target from two GwcNet members in the step, trained with DistributionCE."""
    from midas_loss import (
        ADLTarget,
        DistillationTarget,
        DistributionCE,
        MixtureLaplacianCE,
    )

    root, _ = _data(tmp_path, "GwcNet")
    max_disp = CASES["GwcNet"][3]
    midas: dict[str, Any] = {"TARGET": target}
    if target != "adl":
        midas["ONLINE_ENSEMBLE"] = f"{_online_ensemble(tree, tmp_path)}:members"
    cfg = _config(tree, tmp_path, "GwcNet", root, midas)
    data = yaml.safe_load(cfg.read_text())
    data["DATA_CONFIG"]["DATA_TRANSFORM"]["TRAINING"][:0] = [
        {"NAME": "RandomScale", "SIZE": list(CASES["GwcNet"][2]), "MIN_SCALE": 0.0, "MAX_SCALE": 0.3,
         "SCALE_PROB": 1.0, "STRETCH_PROB": 0.0},
    ]
    for t in data["DATA_CONFIG"]["DATA_TRANSFORM"]["TRAINING"]:
        if t["NAME"] == "RandomCrop":
            t["Y_JITTER"] = True
    cfg.write_text(yaml.safe_dump(data))
    trainer = _trainer(tree, cfg, root)
    get_loss = trainer.model.get_loss
    state = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    batch, loss = _step(trainer)
    assert TARGET_KEY not in batch and torch.isfinite(loss) and float(loss) > 0
    params = dict(trainer.model.named_parameters())
    assert all(torch.isfinite(p.grad).all() for p in params.values() if p.grad is not None)
    if target == "adl":
        assert isinstance(get_loss.target, ADLTarget) and get_loss.online is None
        assert isinstance(get_loss.criterion, MixtureLaplacianCE) and get_loss.criterion.normalize is False
        _, unused = _upstream(trainer, "GwcNet", state, batch)
        assert {n for n, p in params.items() if p.requires_grad and p.grad is None} == unused
    else:
        assert isinstance(get_loss.target, DistillationTarget) and isinstance(get_loss.criterion, DistributionCE)
        dense = get_loss.online(batch)
        b, _, h, w = batch["left"].shape
        assert dense.shape == (b, max_disp, h, w) and torch.isfinite(dense).all()
        torch.testing.assert_close(dense.sum(1), torch.ones(b, h, w), atol=1e-4, rtol=0)


def test_windows_follow_upstreams_crop(tree: Path) -> None:
    """The members' window is located by replaying upstream's own RandomCrop (with Y_JITTER)
    and RightBottomCrop on a coordinate grid: OnlineTarget's rule around the crop, the right
    image's row shift followed, the student's sample and random stream unchanged."""
    from easydict import EasyDict
    from stereo.datasets.dataset_utils import stereo_trans as st

    crop = EasyDict({"SIZE": [8, 12], "Y_JITTER": True})
    inner = st.Compose([st.RandomCrop(crop), st.TransposeImage(EasyDict())])
    T.check_window_cut(inner, (20, 40), (8, 12), 6, 3, jitter=None)
    from midas_loss.openstereo.online import WINDOW_KEY, CleanTwin

    out = CleanTwin(st.Compose([st.RightBottomCrop(EasyDict({"SIZE": [8, 12]})), st.TransposeImage(EasyDict())]),
                    (6, 3))(T.coded_sample((20, 40)))
    assert out[WINDOW_KEY].tolist() == [11, 21, 3, 9]  # rows 9..20, columns 19..40 of the image


def test_one_step_with_online_targets_on_kitti(tree: Path, tmp_path: Path) -> None:
    """Online targets need no cache, so other data sets train too: upstream's KittiDataset
    (uint16 PNG disparities, sparse; images of two sizes) with GwcNet and two GwcNet members on
    windows around the crops, after StereoColorJitter."""
    import numpy as np
    from PIL import Image

    from midas_loss.openstereo.online import CLEAN_LEFT, WINDOW_KEY

    root = tmp_path / "kitti"
    rng = np.random.default_rng(0)
    lines = []
    for i, (h, w) in enumerate([(72, 136), (76, 140)]):
        sub = root / f"{i:02d}"
        sub.mkdir(parents=True)
        wide = rng.integers(0, 256, (h, w + 8, 3), dtype=np.uint8)
        disp = np.where(rng.random((h, w)) < 0.7, 3.0 + 2.0 * rng.random((h, w)), 0.0)  # sparse, as KITTI's
        Image.fromarray(wide[:, 8:]).save(sub / "left.png")
        Image.fromarray(wide[:, 5 : 5 + w]).save(sub / "right.png")
        Image.fromarray((disp * 256).astype(np.uint16)).save(sub / "disp.png")
        lines.append(f"{i:02d}/left.png {i:02d}/right.png {i:02d}/disp.png")
    (root / T.SPLIT).write_text("\n".join(lines) + "\n")
    ens = _online_ensemble(tree, tmp_path)
    cfg = _config(tree, tmp_path, "GwcNet", root, {"ONLINE_ENSEMBLE": f"{ens}:members"})
    data = yaml.safe_load(cfg.read_text())
    data["DATA_CONFIG"]["DATA_INFOS"][0].update(DATASET="KittiDataset", RETURN_RIGHT_DISP=False)
    data["DATA_CONFIG"]["DATA_TRANSFORM"]["TRAINING"][:0] = [
        {"NAME": "StereoColorJitter", "BRIGHTNESS": [0.6, 1.4], "CONTRAST": [0.6, 1.4], "SATURATION": [0, 1.4],
         "HUE": 0.5, "ASYMMETRIC_PROB": 0.2},
    ]
    cfg.write_text(yaml.safe_dump(data))
    trainer = _trainer(tree, cfg, root)
    online = trainer.model.get_loss.online
    batch, loss = _step(trainer)
    assert TARGET_KEY not in batch and torch.isfinite(loss) and float(loss) > 0
    b, _, h, w = batch["left"].shape
    assert batch[CLEAN_LEFT].shape == (b, 3, h + 32, w + CASES["GwcNet"][3] + 32)
    sizes = {(int(r[0]), int(r[1])) for r in batch[WINDOW_KEY]}
    assert all(vh <= 76 and vw <= 140 for vh, vw in sizes)  # each window inside its own image
    target = online(batch)
    assert target.shape[0] == b and target.shape[2:] == (3, h, w) and torch.isfinite(target).all()
