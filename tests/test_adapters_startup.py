"""No silent fallbacks: what a patched ``main.py`` refuses before its first step.

``check_args`` runs right after ``parser.parse_args()`` in every shipped patch and
``check_cache`` once the training samples are listed (checked on the patch text here; the opt-in
tests run the real scripts with refused flags).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import torch

from midas_loss.adapters import gwcnet, pcwnet, psmnet
from midas_loss.adapters.patching import patch_files

GLUE = {"psmnet": psmnet, "gwcnet": gwcnet, "pcwnet": pcwnet}


def _args(name: str, tmp_path: Path, **flags: object) -> argparse.Namespace:
    base: dict[str, object] = {
        "loss": "smoothl1", "midas_cache": None, "preset": None, "midas_logits": False,
        "estimator": "soft_argmin", "maxdisp": 192,
    }
    if name == "psmnet":
        base.update(model="stackhourglass", savemodel=str(tmp_path))
    else:
        base.update(model="gwcnet-gc", dataset="sceneflow")
    if name == "pcwnet":
        base["midas_no_finetune"] = False
    base.update(flags)
    return argparse.Namespace(**base)


def _refused(name: str, tmp_path: Path, **flags: object) -> str:
    messages: list[str] = []
    with pytest.raises(ValueError) as info:
        GLUE[name].check_args(_args(name, tmp_path, **flags), messages.append)
    assert messages == [str(info.value)]  # handed to the parser first (parser.error exits)
    return messages[0]


@pytest.mark.parametrize("name", sorted(GLUE))
def test_flags_that_would_do_nothing_are_refused(name: str, tmp_path: Path) -> None:
    assert "--loss midas: expected --midas-cache DIR" in _refused(name, tmp_path, loss="midas")
    msg = _refused(name, tmp_path, loss="laplacian", midas_cache="c", preset="official")
    assert "--midas-cache: only --loss midas reads it, got --loss laplacian" in msg
    assert "--preset: only --loss midas reads it, got --loss laplacian" in msg
    assert "--midas-logits: only the distribution losses (--loss midas, laplacian, adl, distill) use it, got --loss smoothl1" in _refused(
        name, tmp_path, midas_logits=True
    )
    for ok in ({}, {"loss": "midas", "midas_cache": "c"}, {"loss": "laplacian", "midas_logits": True},
               {"estimator": "dme"}):
        args = _args(name, tmp_path, **ok)
        GLUE[name].check_args(args)
        assert args.preset == "paper"


def test_psmnet_basic_and_a_missing_savemodel_folder(tmp_path: Path) -> None:
    for flags in ({"loss": "midas", "midas_cache": "c"}, {"loss": "laplacian"}, {"estimator": "dme"}):
        msg = _refused("psmnet", tmp_path, model="basic", **flags)
        assert msg.startswith("--model basic: the adapter captures the stacked-hourglass network")
        assert f"got --loss {flags.get('loss', 'smoothl1')} --estimator {flags.get('estimator', 'soft_argmin')}" in msg
    psmnet.check_args(_args("psmnet", tmp_path, model="basic"))  # the upstream run stays possible
    missing = tmp_path / "midas"
    msg = _refused("psmnet", tmp_path, savemodel=str(missing))
    assert f"--savemodel: PSMNet saves a checkpoint there after every epoch but does not create the folder; expected an existing folder, got {str(missing)!r}" in msg


def test_kitti_has_no_cached_targets_and_pcwnet_finetune_flag(tmp_path: Path) -> None:
    for name in ("gwcnet", "pcwnet"):
        msg = _refused(name, tmp_path, loss="midas", midas_cache="c", dataset="kitti")
        assert "--dataset: --loss midas reads the cached targets in the sceneflow data set only" in msg
        assert msg.endswith("got --dataset kitti")
        GLUE[name].check_args(_args(name, tmp_path, loss="laplacian", dataset="kitti"))
    assert "--midas-no-finetune: only the distribution losses (--loss midas, laplacian, adl, distill) use it" in _refused(
        "pcwnet", tmp_path, midas_no_finetune=True
    )


def test_setup_refuses_a_network_the_capture_never_sees(tmp_path: Path) -> None:
    from test_adapters_capture import load

    net, _ = load(tmp_path / "a", "gwcnet")
    _, psm_module = load(tmp_path / "b", "psmnet")
    args = argparse.Namespace(loss="smoothl1", estimator="dme", preset=None, midas_logits=False)
    with pytest.raises(ValueError, match=r"the adapter captures models\.stackhourglass\.disparityregression"):
        psmnet.setup(torch.nn.DataParallel(net), args, module=psm_module)


def test_check_cache_hands_the_problems_to_the_parser(tmp_path: Path) -> None:
    messages: list[str] = []
    args = _args("gwcnet", tmp_path, loss="midas", midas_cache=str(tmp_path), preset="paper")
    with pytest.raises(ValueError, match="the cache does not fit this run"):
        gwcnet.check_cache(args, ["disparity/TRAIN/A/0000/left/0006.pfm"], error=messages.append)
    assert "1 of 1 have none" in messages[0]
    assert gwcnet.check_cache(_args("gwcnet", tmp_path), ["x"]) is None  # no --midas-cache: nothing to check


@pytest.mark.parametrize("name", sorted(GLUE))
def test_shipped_patches_run_the_checks_before_training(name: str) -> None:
    """In main.py's post-image: parse, check the flags, list the samples, check the cache, then
    build the training loader."""
    (patch,) = patch_files(name)
    text = patch.read_text().replace("\r", "").split("diff --git a/main.py b/main.py")[1]
    new = [ln[1:].strip() for ln in text.splitlines() if ln[:1] in (" ", "+") and not ln.startswith("+++")]

    def at(prefix: str) -> int:
        return next(i for i, ln in enumerate(new) if ln.startswith(prefix))

    train_list = "all_left_img," if name == "psmnet" else "train_dataset ="
    assert at("args = parser.parse_args()") < at("midas_adapter.check_args(args, parser.error)")
    assert at("midas_adapter.check_args(") < at(train_list) < at("midas_adapter.check_cache(args, ")
    assert at("midas_adapter.check_cache(") < at("TrainImgLoader =")
    assert f"from midas_loss.adapters import {name} as midas_adapter" in new
    assert at("parser.add_argument('--preset', default=None,") >= 0
