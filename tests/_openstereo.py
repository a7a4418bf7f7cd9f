"""Helpers of the OpenStereo plug-in tests: a synthetic SceneFlow-layout data set, its target
cache, configs, and a clean import of one OpenStereo tree (the fake one or a checkout)."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image

from midas_loss.io import save_target, write_pfm

FAKE_TREE = Path(__file__).resolve().parent / "fake_openstereo"
SPLIT = "split_train.txt"
IMAGENET = {"MEAN": [0.485, 0.456, 0.406], "STD": [0.229, 0.224, 0.225]}


def write_sceneflow(root: Path, n: int = 2, size: tuple[int, int] = (24, 48), shift: int = 1) -> list[str]:
    """``n`` textured pairs (right = left shifted by a disparity ramp), PFM disparities, the
    split file ``root/SPLIT`` (paths relative to root). Returns the split's lines."""
    h, w = size
    rng = np.random.default_rng(0)
    lines = []
    for i in range(n):
        sub = root / "frames_cleanpass" / "TRAIN" / f"{i:04d}"
        dsub = root / "disparity" / "TRAIN" / f"{i:04d}"
        sub.mkdir(parents=True, exist_ok=True)
        dsub.mkdir(parents=True, exist_ok=True)
        left = rng.integers(0, 256, (h, w + 16, 3), dtype=np.uint8)
        disp = (shift + np.linspace(0, 3, w, dtype=np.float32)[None, :] + i).repeat(h, 0)
        cols = np.clip(np.arange(w)[None, :] - np.rint(disp).astype(int) + 8, 0, w + 15)
        right = left[np.arange(h)[:, None], cols]
        Image.fromarray(left[:, 8 : 8 + w]).save(sub / "left.png")
        Image.fromarray(right).save(sub / "right.png")
        write_pfm(dsub / "left.pfm", disp)
        lines.append(f"{sub.relative_to(root)}/left.png {sub.relative_to(root)}/right.png {dsub.relative_to(root)}/left.pfm")
    (root / SPLIT).write_text("\n".join(lines) + "\n")
    return lines


def write_cache(cache: Path, root: Path, lines: list[str], num_bins: int, slots: int = 2) -> None:
    """One target per sample: slot 0 at the label (w 0.7, b 1), slot 1 two bins above (w 0.3);
    ``mu`` of slot 0 is the disparity map itself (alignment checks compare them). The first
    sample gets one slot less, so batches need padding."""
    from midas_loss.io import read_disparity

    for i, line in enumerate(lines):
        rel = line.split()[2]
        disp = read_disparity(str(root / rel)).astype(np.float32)
        k = slots - 1 if i == 0 and slots > 1 else slots
        params = np.zeros((k, 3, *disp.shape), np.float32)
        params[:, 2] = 1.0
        params[0, 0], params[0, 1], params[0, 2] = (0.7 if k > 1 else 1.0), disp, 1.0
        if k > 1:
            params[1, 0], params[1, 1], params[1, 2] = 0.3, disp + 2, 2.0
        out = cache / Path(rel).with_suffix(".npz")
        save_target(out, params, {"num_bins": num_bins})


def model_cfg(name: str, max_disp: int) -> dict[str, Any]:
    cfg: dict[str, Any] = {"NAME": name, "MAX_DISP": max_disp, "FIND_UNUSED_PARAMETERS": False,
                           "CKPT": -1, "PRETRAINED_MODEL": ""}
    if name == "GwcNet":
        cfg.update(NUM_GROUPS=4, USE_CONCAT_VOLUME=True, CONCAT_CHANNELS=4, DOWNSAMPLE=4)
    if name == "IGEV":
        cfg.update(TRAIN_ITERS=2, VALID_ITERS=2, HIDDEN_DIMS=[32, 32, 32], N_GRU_LAYERS=3,
                   N_DOWNSAMPLE=2, SLOW_FAST_GRU=True, CORR_LEVELS=2, CORR_RADIUS=4)
    return cfg


def write_config(
    path: Path,
    name: str,
    root: Path,
    *,
    max_disp: int = 8,
    crop: tuple[int, int] = (16, 32),
    midas: dict[str, Any] | None = None,
    amp: bool = False,
    batch: int = 2,
    extra_train: list[dict[str, Any]] | None = None,
    model: dict[str, Any] | None = None,
) -> Path:
    """An OpenStereo config for the synthetic data (1 epoch, 1 iteration)."""
    normalize = [] if name == "IGEV" else [{"NAME": "NormalizeImage", **IMAGENET}]
    split = str(root / SPLIT)
    cfg: dict[str, Any] = {
        "DATA_CONFIG": {
            "DATA_INFOS": [{"DATASET": "SceneFlowDataset", "RETURN_RIGHT_DISP": False,
                            "DATA_SPLIT": {"TRAINING": split, "EVALUATING": split, "TESTING": split}}],
            "DATA_TRANSFORM": {
                "TRAINING": [{"NAME": "RandomCrop", "SIZE": list(crop), "Y_JITTER": False},
                             *(extra_train or []), {"NAME": "TransposeImage"}, {"NAME": "ToTensor"},
                             *normalize],
                "EVALUATING": [{"NAME": "RandomCrop", "SIZE": list(crop), "Y_JITTER": False},
                               {"NAME": "TransposeImage"}, {"NAME": "ToTensor"}, *normalize],
            },
        },
        "MODEL": {**model_cfg(name, max_disp), **(model or {})},
        "OPTIMIZATION": {"BATCH_SIZE_PER_GPU": batch, "FREEZE_BN": False, "SYNC_BN": False,
                         "AMP": amp, "NUM_EPOCHS": 1, "MAX_ITER": 1,
                         "OPTIMIZER": {"NAME": "SGD", "LR": 0.001},
                         "SCHEDULER": {"NAME": "MultiStepLR", "GAMMA": 0.1, "MILESTONES": [10], "ON_EPOCH": True}},
        "EVALUATOR": {"BATCH_SIZE_PER_GPU": 1, "MAX_DISP": max_disp, "METRIC": ["epe"]},
        "TRAINER": {"EVAL_INTERVAL": 1, "CKPT_SAVE_INTERVAL": 1, "MAX_CKPT_SAVE_NUM": 1,
                    "LOGGER_ITER_INTERVAL": 1, "TRAIN_VISUALIZATION": False, "EVAL_VISUALIZATION": False},
    }
    if midas is not None:
        cfg["MIDAS"] = midas
    path.write_text(yaml.safe_dump(cfg))
    return path


def purge_openstereo() -> None:
    """Forget every imported module of an OpenStereo tree (``stereo``, ``cfgs``, the entry
    point), so another tree can be imported."""
    for name in list(sys.modules):
        if name.split(".")[0] in ("stereo", "cfgs", "openstereo_tools_train"):
            del sys.modules[name]


def use_tree(root: Path) -> None:
    """Import ``root``'s OpenStereo from scratch (sys.path first entry)."""
    purge_openstereo()
    while str(root) in sys.path:
        sys.path.remove(str(root))
    sys.path.insert(0, str(root))


def leave_tree(root: Path) -> None:
    purge_openstereo()
    while str(root) in sys.path:
        sys.path.remove(str(root))
    while "./" in sys.path:
        sys.path.remove("./")


def env_with_path(extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([extra, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def build_trainer(cfg: Path, root: Path, *, dist: bool = False) -> tuple[Any, Any]:
    """OpenStereo's trainer for a prepared config ``cfg`` (see ``midas_loss.openstereo.train.
    prepare``) with every data set read from ``root``, and the loaded config."""
    import logging
    import types

    import stereo.modeling
    from stereo.utils import common_utils

    cfgs = common_utils.to_attr(common_utils.config_loader(str(cfg)))
    for info in cfgs.DATA_CONFIG.DATA_INFOS:
        info.DATA_PATH = str(root)
    args = types.SimpleNamespace(dist_mode=dist, workers=0, run_mode="train")
    return stereo.modeling.build_trainer(args, cfgs, 0, 0, logging.getLogger("fake_os"), None), cfgs


# --- the fake tree's fixtures and tools (test_openstereo_fake*.py) ------------------------------


def fake_data(tmp: Path, num_bins: int) -> dict[str, Path]:
    """The synthetic data set under ``tmp`` and its target cache."""
    root = tmp / "SceneFlow"
    lines = write_sceneflow(root)
    write_cache(tmp / "cache", root, lines, num_bins)
    return {"tmp": tmp, "root": root, "cache": tmp / "cache"}


def fake_tree() -> Iterator[Path]:
    """The fake tree imported for one test (a fixture's body)."""
    use_tree(FAKE_TREE)
    yield FAKE_TREE
    leave_tree(FAKE_TREE)


def fake_trainer(data: dict[str, Path], name: str, midas: dict[str, Any] | None, *, max_disp: int,
                 dist: bool = False, **kw: Any) -> Any:
    """The fake tree's trainer of model ``name`` for a config written with ``midas``."""
    from midas_loss.openstereo.train import prepare

    cfg = write_config(data["tmp"] / f"{name}.yaml", name, data["root"], max_disp=max_disp, midas=midas, **kw)
    prepare(str(FAKE_TREE), str(cfg), force=True, cpu=True, data_paths={"SceneFlowDataset": str(data["root"])})
    return build_trainer(cfg, data["root"], dist=dist)[0]


def spy_losses(trainer: Any) -> list[tuple[dict[str, Any], Any]]:
    """Record (batch, loss) of every get_loss call of ``trainer``'s model."""
    import torch

    inner = trainer.model.module if hasattr(trainer.model, "module") else trainer.model
    real, seen = inner.get_loss, []

    def spy(preds: dict[str, Any], batch: dict[str, Any]) -> Any:
        loss, info = real(preds, batch)
        seen.append(({k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}, loss.detach()))
        return loss, info

    inner.get_loss = spy
    return seen


def fake_ensemble(data: dict[str, Path], tmp: Path, num_bins: int) -> str:
    """An ensemble spec of two fake GwcNet members loaded from checkpoints (weights_only)."""
    import torch

    from midas_loss.openstereo import stub_optional_models

    cfg = write_config(tmp / "member.yaml", "GwcNet", data["root"], max_disp=num_bins)
    stub_optional_models()
    import stereo.modeling.models.gwcnet.gwcnet as gw
    from stereo.utils import common_utils

    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        net = gw.GwcNet(common_utils.to_attr(common_utils.config_loader(str(cfg))).MODEL)
        torch.save({"model_state": net.state_dict()}, tmp / f"m{seed}.pth")
        paths.append(str(tmp / f"m{seed}.pth"))
    spec = tmp / "online_ensemble.py"
    spec.write_text(
        "from midas_loss.openstereo import member\n"
        f"def members():\n    return [member({str(cfg)!r}, p, repo={str(FAKE_TREE)!r}, force=True) for p in {paths!r}]\n"
    )
    return f"{spec}:members"


# --- the members' window around the crop (test_openstereo_windows.py, the opt-in tests) ---------


def coded_sample(size: tuple[int, int]) -> dict[str, Any]:
    """A sample whose every pixel says where it is: left y * W + x + 1, right the same + 0.5
    (3 channels, float32); the disparity a copy of the left's first channel."""
    h, w = size
    code = (np.arange(h)[:, None] * w + np.arange(w)[None, :]).astype(np.float32)
    left, right = np.repeat(code[..., None] + 1.0, 3, -1), np.repeat(code[..., None] + 0.5, 3, -1)
    return {"left": left, "right": right, "disp": left[..., 0].copy()}


def check_window_cut(inner: Any, size: tuple[int, int], crop: tuple[int, int], num_bins: int, margin: int, *,
                     jitter: tuple[float, float] | None, seeds: int = 40) -> None:
    """``CleanTwin(inner, (num_bins, margin))`` on coded samples, for ``seeds`` seeds: the
    student's sample and the random stream are ``inner``'s alone; the members' window is
    ``OnlineTarget``'s rule around the crop (the right image's rows shifted as the crop shifted
    them), zero-padded; the student's crop is the window's, scaled by one factor in ``jitter``
    (None: equal). Both a row shift and a clipped window must occur."""
    import random

    from midas_loss.online import crop_window
    from midas_loss.openstereo.online import (
        CLEAN_LEFT,
        CLEAN_RIGHT,
        WINDOW_KEY,
        CleanTwin,
    )

    height, width = size
    h, w = crop
    twin = CleanTwin(inner, (num_bins, margin))
    full = coded_sample(size)
    shifts, clipped = set(), 0
    for seed in range(seeds):
        random.seed(seed)
        np.random.seed(seed)  # noqa: NPY002
        plain = inner(coded_sample(size))
        state = (random.getstate(), np.random.get_state()[1].copy())  # noqa: NPY002
        random.seed(seed)
        np.random.seed(seed)  # noqa: NPY002
        out = twin(coded_sample(size))
        for k in ("left", "right", "disp"):
            assert np.array_equal(np.asarray(out[k]), np.asarray(plain[k])), (seed, k)
        assert random.getstate() == state[0] and np.array_equal(np.random.get_state()[1], state[1])  # noqa: NPY002
        y1, x1 = divmod(int(out["disp"][0, 0]) - 1, width)
        vh, vw, cy, cx = (int(v) for v in out[WINDOW_KEY])
        cl, cr = np.asarray(out[CLEAN_LEFT]).transpose(1, 2, 0), np.asarray(out[CLEAN_RIGHT]).transpose(1, 2, 0)
        assert cl.shape == (h + 2 * margin, w + num_bins + 2 * margin, 3) and cr.shape == cl.shape
        dy = int(cr[cy, cx, 0] - 0.5) // width - y1
        top, lft, bot, rgt = crop_window((y1, x1, h, w), size, num_bins, margin)
        top, bot = max(top, -dy), min(bot, height - dy)
        assert (vh, vw, cy, cx) == (bot - top, rgt - lft, y1 - top, x1 - lft), seed
        assert np.array_equal(cl[:vh, :vw], full["left"][top:bot, lft:rgt])
        assert np.array_equal(cr[:vh, :vw], full["right"][top + dy : bot + dy, lft:rgt])
        assert not cl[vh:].any() and not cl[:, vw:].any() and not cr[vh:].any()
        ratio = np.asarray(out["left"]).transpose(1, 2, 0) / cl[cy : cy + h, cx : cx + w]
        assert np.allclose(ratio, ratio.flat[0])
        assert jitter[0] <= ratio.flat[0] <= jitter[1] if jitter else ratio.flat[0] == 1
        shifts.add(dy)
        clipped += (vh, vw) != (h + 2 * margin, w + num_bins + 2 * margin)
    assert len(shifts) > 1 and clipped, (shifts, clipped)
