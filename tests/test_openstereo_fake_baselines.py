"""The paper's baselines through midas_loss.openstereo (``MIDAS.TARGET``) against the fake
OpenStereo tree: a training step with ADL's target (from each crop's label, no cache, no
ensemble) and with each distillation method (dense targets from two members in the step),
the loss equal to the family's loss on what the step saw, and the start-up refusals."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import _openstereo as T
import pytest
import torch
import yaml

from midas_loss import (
    ADLTarget,
    DistillationTarget,
    DistributionCE,
    MixtureLaplacianCE,
    OnlineTarget,
    adl_target,
)
from midas_loss.openstereo import LOGITS_KEY, MODELS, TARGET_KEY
from midas_loss.openstereo.online import CLEAN_LEFT, CLEAN_RIGHT, WINDOW_KEY
from midas_loss.openstereo.train import prepare

D = 8
CROP = (16, 32)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return T.fake_data(tmp_path_factory.mktemp("fake_os_baselines"), D)


@pytest.fixture()
def tree() -> Iterator[Path]:
    yield from T.fake_tree()


def _config(data: dict[str, Path], tmp: Path, name: str, midas: dict[str, Any], *, dataset: str = "SceneFlowDataset",
            extra_train: list[dict[str, Any]] | None = None, tag: str = "") -> Path:
    cfg = T.write_config(tmp / f"{name}_baseline{tag}.yaml", name, data["root"], max_disp=D, crop=CROP, midas=midas,
                         extra_train=extra_train)
    c = yaml.safe_load(cfg.read_text())
    c["DATA_CONFIG"]["DATA_INFOS"][0]["DATASET"] = dataset
    cfg.write_text(yaml.safe_dump(c))
    return cfg


def _step(cfg: Path, data: dict[str, Path]) -> tuple[Any, list[str], dict[str, Any], list[torch.Tensor], torch.Tensor]:
    """One training step: (the model's loss, what was registered, the batch, the heads' logits, the loss)."""
    done = prepare(str(T.FAKE_TREE), str(cfg), force=True, cpu=True, data_paths={"SceneFlowDataset": str(data["root"])})
    trainer, _ = T.build_trainer(cfg, data["root"])
    get_loss = trainer.model.get_loss
    seen = []

    def spy(preds: dict[str, Any], batch: dict[str, Any]) -> Any:
        loss, info = get_loss(preds, batch)
        seen.append(({k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()},
                     [lg.detach().clone() for lg in preds[LOGITS_KEY]], loss.detach()))
        return loss, info

    trainer.model.get_loss = spy
    before = [p.detach().clone() for p in trainer.model.parameters()]
    trainer.train(0)
    (batch, logits, loss), = seen
    assert TARGET_KEY not in batch and torch.isfinite(loss) and float(loss) > 0
    assert any(not torch.equal(a, p) for a, p in zip(before, trainer.model.parameters(), strict=True))
    return get_loss, done, batch, logits, loss


@pytest.mark.parametrize("dataset", ["SceneFlowDataset", "KittiDataset"])
def test_adl_training_step_from_the_crops_label(tree: Path, data: dict[str, Path], tmp_path: Path, dataset: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """ADL needs neither a cache nor members: upstream's data sets stay, any transform is
    allowed (RandomFlip after the crop, refused with a cache), and the loss is
    MixtureLaplacianCE(normalize=False) against ADL's target of the label the student saw."""
    cfg = _config(data, tmp_path, "PSMNet", {"TARGET": "adl"}, dataset=dataset,
                  extra_train=[{"NAME": "RandomFlip", "PROB": 1.0}])
    get_loss, done, batch, logits, loss = _step(cfg, data)
    assert isinstance(get_loss.target, ADLTarget) and get_loss.online is None
    assert isinstance(get_loss.criterion, MixtureLaplacianCE) and get_loss.criterion.normalize is False
    assert not any(d.startswith("stereo.datasets") for d in done) and "stereo.modeling:PSMNet" in done
    assert CLEAN_LEFT not in batch and WINDOW_KEY not in batch
    note = capsys.readouterr().out
    assert ("MIDAS.TARGET adl: ADLTarget from each crop's label in the loss (no cache, no ensemble), trained with "
            "MixtureLaplacianCE(normalize=False)") in note
    disp = batch["disp"].float()
    mask = (disp > 0) & (disp < D)
    want = adl_target(disp, D)
    weights = MODELS["PSMNet"].weights
    ref = MixtureLaplacianCE(D, weights=weights, from_logits=True, normalize=False)(logits, want, disp, mask)
    assert float(loss) == pytest.approx(float(ref), rel=1e-5)


#: method -> (members' window around the crop, DISTILL_MEMBER)
_METHODS = {"kd": (False, 1), "average": (True, None), "entropy": (False, None), "confidence": (True, None)}


@pytest.mark.parametrize("method", list(_METHODS))
def test_distillation_training_step(tree: Path, data: dict[str, Path], tmp_path: Path, method: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    """Each distillation method: the members build a dense target (B, D, h, w) in the step
    (with and without their window), the student trains with DistributionCE on it; kd's
    DISTILL_MEMBER picks the teacher."""
    windows, member = _METHODS[method]
    midas: dict[str, Any] = {"TARGET": method, "ONLINE_ENSEMBLE": T.fake_ensemble(data, tmp_path, D),
                             "ONLINE_WINDOWS": windows}
    if member is not None:
        midas["DISTILL_MEMBER"] = member
    get_loss, done, batch, logits, loss = _step(_config(data, tmp_path, "PSMNet", midas), data)
    assert "stereo.datasets:SceneFlowDataset" in done
    assert f"MIDAS.TARGET {method}: DistillationTarget dense (B, D, h, w), from the members of" in capsys.readouterr().out
    online = get_loss.online
    assert isinstance(get_loss.target, DistillationTarget) and online.target is get_loss.target
    assert isinstance(get_loss.criterion, DistributionCE)
    members = list(online.online.members)
    if member is not None:  # kd: the teacher's own distribution, i.e. the average of it alone
        members, construction = [members[member]], DistillationTarget("average")
    else:
        construction = DistillationTarget(method)
    disp = batch["disp"].float()
    h, w = CROP
    scale, shift = online.scale, online.shift
    if windows:
        where = batch[WINDOW_KEY].tolist()
        want = OnlineTarget(members, num_bins=D, target=construction)(
            [batch[CLEAN_LEFT][i, :, :vh, :vw] * scale[0] + shift[0] for i, (vh, vw, _, _) in enumerate(where)],
            [batch[CLEAN_RIGHT][i, :, :vh, :vw] * scale[0] + shift[0] for i, (vh, vw, _, _) in enumerate(where)],
            disp, [(cy, cx, h, w) for _, _, cy, cx in where])
    else:
        assert WINDOW_KEY not in batch
        want = OnlineTarget(members, num_bins=D, target=construction)(
            batch["left"] * scale + shift, batch["right"] * scale + shift, disp)
    assert want.shape == (2, D, h, w)
    torch.testing.assert_close(want.sum(1), torch.ones(2, h, w), atol=1e-5, rtol=0)
    torch.testing.assert_close(online(batch), want, atol=1e-6, rtol=0)
    mask = (disp > 0) & (disp < D)
    ref = DistributionCE(D, weights=MODELS["PSMNet"].weights, from_logits=True)(logits, want, disp, mask)
    assert float(loss) == pytest.approx(float(ref), rel=1e-5)


def test_start_up_refusals(tree: Path, data: dict[str, Path], tmp_path: Path) -> None:
    """Every combination that cannot work stops at start-up, naming the key, the expected and
    the given value: in prepare (the config) or when the members load (DISTILL_MEMBER)."""
    spec = T.fake_ensemble(data, tmp_path, D)
    cases = [
        ({"TARGET": "adl", "CACHE_DIR": str(data["cache"])},
         r"MIDAS.CACHE_DIR: expected none with MIDAS.TARGET adl .* no cache, no ensemble\), got '"),
        ({"TARGET": "adl", "ONLINE_ENSEMBLE": spec}, r"MIDAS.ONLINE_ENSEMBLE: expected none with MIDAS.TARGET adl"),
        ({"TARGET": "adl", "PRESET": "official"}, r"MIDAS.PRESET: expected 'paper' with MIDAS.TARGET adl .* got 'official'"),
        ({"TARGET": "adl", "ONLINE_WINDOWS": False},
         r"MIDAS.ONLINE_WINDOWS: expected only with MIDAS.ONLINE_ENSEMBLE, got it with MIDAS.TARGET adl"),
        ({"TARGET": "kd", "CACHE_DIR": str(data["cache"])},
         r"MIDAS.CACHE_DIR: expected none with MIDAS.TARGET kd \(a dense distillation target"),
        ({"TARGET": "entropy"}, r"MIDAS.ONLINE_ENSEMBLE: expected the ensemble spec of the members MIDAS.TARGET entropy"),
        ({"TARGET": "average", "ONLINE_ENSEMBLE": spec, "PRESET": "official"},
         r"MIDAS.PRESET: expected 'paper' with MIDAS.TARGET average"),
        ({"TARGET": "confidence", "ONLINE_ENSEMBLE": spec, "NUM_SLOTS": 3},
         r"MIDAS.NUM_SLOTS: expected only with MIDAS.TARGET midas"),
        ({"TARGET": "confidence", "ONLINE_ENSEMBLE": spec, "DISTILL_MEMBER": 1},
         r"MIDAS.DISTILL_MEMBER: expected only with MIDAS.TARGET kd .* got 1 with MIDAS.TARGET confidence"),
        ({"CACHE_DIR": str(data["cache"]), "DISTILL_TEMPERATURE": 2.0},
         r"MIDAS.DISTILL_TEMPERATURE: expected only with MIDAS.TARGET entropy .* got 2.0 with MIDAS.TARGET midas"),
        ({"TARGET": "entropy", "ONLINE_ENSEMBLE": spec, "DISTILL_LABEL_SCALE": 0.5},
         r"MIDAS.DISTILL_LABEL_SCALE: expected only with MIDAS.TARGET confidence .* got 0.5 with MIDAS.TARGET entropy"),
    ]
    for i, (midas, message) in enumerate(cases):
        T.use_tree(T.FAKE_TREE)
        cfg = _config(data, tmp_path, "GwcNet", midas, tag=str(i))
        with pytest.raises(ValueError, match=message):
            prepare(str(T.FAKE_TREE), str(cfg), force=True, cpu=True)
    T.use_tree(T.FAKE_TREE)
    with pytest.raises(ValueError, match=r"MIDAS.DISTILL_MEMBER: expected the index of one of the 2 members of "
                                         r".*online_ensemble.py:members \(0 to 1\), got 2"):
        T.fake_trainer(data, "GwcNet", {"TARGET": "kd", "ONLINE_ENSEMBLE": spec, "DISTILL_MEMBER": 2}, max_disp=D)
