"""Helpers of the OpenStereo plug-in tests: a synthetic SceneFlow-layout data set, its target
cache, configs, and a clean import of one OpenStereo tree (the fake one or a checkout)."""

from __future__ import annotations

import os
import sys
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
