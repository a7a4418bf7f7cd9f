"""midas_loss.openstereo against a fake OpenStereo tree (tests/fake_openstereo): registration,
the data set with cached targets, every supported model's training step, DME at evaluation,
the self-test, DDP's use of every parameter, the launcher and the ensemble members."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import _openstereo as T
import pytest
import torch

from midas_loss import dme
from midas_loss.openstereo import (
    LOGITS_KEY,
    MODELS,
    TARGET_KEY,
    HeadRecorder,
    SelfTestError,
    self_test,
)

D = 8


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return T.fake_data(tmp_path_factory.mktemp("fake_os"), D)


@pytest.fixture()
def tree() -> Iterator[Path]:
    yield from T.fake_tree()


def _trainer(data: dict[str, Path], name: str, midas: dict[str, Any] | None, **kw: Any) -> Any:
    return T.fake_trainer(data, name, midas, max_disp=D, **kw)


_spy = T.spy_losses


def _midas(data: dict[str, Path], **kw: Any) -> dict[str, Any]:
    return {"CACHE_DIR": str(data["cache"]), **kw}


@pytest.mark.parametrize("name", list(MODELS))
def test_training_step_with_midas(tree: Path, data: dict[str, Path], name: str) -> None:
    trainer = _trainer(data, name, _midas(data))
    assert type(trainer).__name__.startswith("Midas")
    seen = _spy(trainer)
    before = [p.detach().clone() for p in trainer.model.parameters()]
    trainer.train(0)
    (batch, loss), = seen
    assert torch.isfinite(loss) and float(loss) > 0
    assert batch[TARGET_KEY].shape == (2, 2, 3, 16, 32)  # padded to K = 2 (sample 0 has 1 slot)
    # alignment: slot 0's mu is the disparity map, cut to the same window
    torch.testing.assert_close(batch[TARGET_KEY][:, 0, 1], batch["disp"], atol=0.01, rtol=0)
    assert any(not torch.equal(a, p) for a, p in zip(before, trainer.model.parameters(), strict=True))


def test_without_midas_the_loss_is_upstreams(tree: Path, data: dict[str, Path]) -> None:
    trainer = _trainer(data, "GwcNet", None)
    import stereo.modeling.models.gwcnet.gwcnet as gw

    assert type(trainer).__name__ == "MidasTrainer" or type(trainer).midas_base.__name__ == "Trainer"
    state = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    torch.manual_seed(0)
    seen = _spy(trainer)
    trainer.train(0)
    (batch, loss), = seen
    assert TARGET_KEY not in batch
    net = gw.GwcNet(trainer.cfgs.MODEL)
    net.load_state_dict(state)
    net.train()
    ref, _ = net.get_loss(net(dict(batch)), batch)
    assert float(loss) == float(ref.detach())


def test_amp_with_midas_stays_finite(tree: Path, data: dict[str, Path]) -> None:
    trainer = _trainer(data, "PSMNet", _midas(data), amp=True, model={})
    trainer.amp_dtype = torch.bfloat16
    seen = _spy(trainer)
    trainer.train(0)
    assert torch.isfinite(seen[0][1]) and seen[0][1].dtype == torch.float32
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())


def test_dme_at_evaluation_and_no_targets(tree: Path, data: dict[str, Path]) -> None:
    trainer = _trainer(data, "MSNet2D", _midas(data, ESTIMATOR="dme"))
    assert not trainer.eval_set.datasets[0].midas_targets
    sample = trainer.eval_set[0]
    assert TARGET_KEY not in sample
    model = trainer.model.eval()
    probe = HeadRecorder(model, MODELS["MSNet2D"], when="always")
    batch = {"left": sample["left"][None], "right": sample["right"][None]}
    with torch.no_grad():
        out = model(dict(batch))
    (last,) = probe.logits()
    probe.remove()
    want = dme(torch.softmax(last.float(), 1))
    torch.testing.assert_close(out["disp_pred"], want)
    assert LOGITS_KEY not in out


def test_refused_transform_and_unsupported_model(tree: Path, data: dict[str, Path]) -> None:
    with pytest.raises(ValueError, match=r"RandomFlip \(flips the images and the disparity only\)"):
        _trainer(data, "GwcNet", _midas(data), extra_train=[{"NAME": "RandomFlip", "PROB": 0.5}])
    T.use_tree(T.FAKE_TREE)
    with pytest.raises(ValueError, match=r"MIDAS.ESTIMATOR: IGEV's final disparity does not come from a volume"):
        _trainer(data, "IGEV", _midas(data, ESTIMATOR="dme"))


def test_start_up_checks_every_cache_file(tree: Path, data: dict[str, Path], tmp_path: Path) -> None:
    """Each training sample's file, not only the first: the second one missing, built for other
    bins or with another preset is refused at start-up, naming OpenStereo's setting."""
    import shutil

    from midas_loss.io import load_target, save_target

    lines = (data["root"] / T.SPLIT).read_text().split()
    second = Path(lines[5]).with_suffix(".npz")  # the second sample's disparity, mirrored
    cases = [
        (None, r"MIDAS.CACHE_DIR: expected a cache file for every training sample, but 1 of 2 have none in .*"
               r"\(generate them: midas-loss generate --root DATA_PATH --out "),
        ({"num_bins": 16}, r"MODEL.MAX_DISP: expected the 16 disparity bins the cache was generated for \(1 file"),
        ({"num_bins": D, "settings": {"preset": "official"}},
         r"MIDAS.PRESET: expected 'official', the preset of the cached targets \(1 file\(s\), .* got MIDAS.PRESET paper"),
        ({"num_bins": D, "settings": {"target": "adl"}},  # ADL's cache: MIDAS.TARGET adl builds it from the crop
         r"MIDAS.CACHE_DIR: expected cached 'midas' targets, but 1 file\(s\) hold 'adl' targets \(written by "
         r"midas-loss generate --root DATA_PATH --target adl"),
    ]
    for i, (meta, message) in enumerate(cases):
        cache = tmp_path / f"cache{i}"
        shutil.copytree(data["cache"], cache)
        params = load_target(str(cache / second))
        (cache / second).unlink()
        if meta is not None:
            save_target(cache / second, params, meta)
        T.use_tree(T.FAKE_TREE)
        with pytest.raises(ValueError, match=message):
            _trainer(data, "GwcNet", {"CACHE_DIR": str(cache)})


def test_self_test_fails_loudly_on_another_layout(tree: Path, data: dict[str, Path]) -> None:
    trainer = _trainer(data, "GwcNet", _midas(data))
    model = trainer.model
    spec = dataclasses.replace(MODELS["GwcNet"], weights=(1.0, 1.0, 1.0))
    with pytest.raises(SelfTestError, match=r"expected 3 captured heads of shape \(1, 8, 16, 32\), got 4"):
        self_test(model, spec, D, (16, 32), "cpu")
    assert self_test(model, MODELS["GwcNet"], D, (16, 32), "cpu") == [(1, D, 16, 32)] * 4


@pytest.mark.parametrize("targets", ["cache", "online", "adl", "average"])
def test_ddp_sees_every_parameter_used(tree: Path, data: dict[str, Path], tmp_path: Path, targets: str) -> None:
    """IGEV with MIDAS drops the smooth-L1 of the upsampled initial disparity; DDP without
    find_unused_parameters must still run two steps (online: the rank holds the members, which
    DDP does not see), also with the baselines' targets brought to the quarter grid (ADL's from
    the label, a dense distillation target from the members)."""
    import torch.distributed as dist

    midas = {
        "cache": lambda: _midas(data),
        "online": lambda: {"ONLINE_ENSEMBLE": T.fake_ensemble(data, tmp_path, D)},
        "adl": lambda: {"TARGET": "adl"},
        "average": lambda: {"TARGET": "average", "ONLINE_ENSEMBLE": T.fake_ensemble(data, tmp_path, D)},
    }[targets]()
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        trainer = _trainer(data, "IGEV", midas, dist=True, model={"FIND_UNUSED_PARAMETERS": False})
        assert isinstance(trainer.model, torch.nn.parallel.DistributedDataParallel)
        trainer.max_iter = 2
        trainer.train_loader = [next(iter(trainer.train_loader))] * 2
        trainer.train_sampler = types.SimpleNamespace(set_epoch=lambda e: None)
        trainer.train(0)
        if targets in ("online", "average"):
            members = trainer.model.module.get_loss.online.online.members
            assert not any(p.requires_grad or p.grad is not None for p in members.parameters())
            assert not any(k.startswith("members") for k in trainer.model.state_dict())
    finally:
        dist.destroy_process_group()


def test_launcher_runs_the_entry_point(tree: Path, data: dict[str, Path], monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    from midas_loss.openstereo.train import main

    cfg = T.write_config(data["tmp"] / "launch.yaml", "PSMNet", data["root"], max_disp=D, midas=_midas(data))
    monkeypatch.chdir(T.FAKE_TREE)
    main(["--midas_force_commit", "--midas_cpu", "--midas_data_path", f"SceneFlowDataset={data['root']}",
          "--cfg_file", str(cfg), "--save_root_dir", str(data["tmp"] / "out")])
    out = capsys.readouterr().out
    registered = next(line for line in out.splitlines() if "registered" in line)
    assert "stereo.modeling:PSMNet" in registered and "stereo.datasets:SceneFlowDataset" in registered
    assert "Loss:" in out and "epe" in out
    assert (data["tmp"] / "out" / "PSMNet" / "default" / "ckpt" / "checkpoint_epoch_0.pth").is_file()
    import torch.distributed as dist

    assert dist.init_process_group.__module__ == "torch.distributed.distributed_c10d"  # shims undone


def test_members_from_fake_checkpoints(tree: Path, data: dict[str, Path], tmp_path: Path) -> None:
    from midas_loss.offline.ensemble import load_ensemble
    from midas_loss.openstereo import member

    cfg = T.write_config(tmp_path / "gwc.yaml", "GwcNet", data["root"], max_disp=D)
    from midas_loss.openstereo import stub_optional_models

    stub_optional_models()  # member() does this; the test imports the model module first
    import stereo.modeling.models.gwcnet.gwcnet as gw
    from stereo.utils import common_utils

    torch.manual_seed(0)
    net = gw.GwcNet(common_utils.to_attr(common_utils.config_loader(str(cfg))).MODEL)
    torch.save({"epoch": 0, "model_state": {"module." + k: v for k, v in net.state_dict().items()}}, tmp_path / "w.pth")
    spec_file = tmp_path / "ensemble.py"
    spec_file.write_text(
        "from midas_loss.openstereo import member\n"
        f"def members():\n    return [member({str(cfg)!r}, {str(tmp_path / 'w.pth')!r}, repo={str(T.FAKE_TREE)!r}, force=True)]\n"
    )
    (m,) = load_ensemble(f"{spec_file}:members")
    left, right = torch.rand(2, 3, 12, 28), torch.rand(2, 3, 12, 28)
    with torch.no_grad():
        vol = m(left, right)
    assert vol.shape == (2, D, 12, 28)
    torch.testing.assert_close(vol.sum(1), torch.ones(2, 12, 28))
    # the same as the network on the padded, re-normalised pair (ImageNet in both: unchanged)
    net.eval()
    probe = HeadRecorder(net, MODELS["GwcNet"], when="always")
    pad = torch.nn.functional.pad
    with torch.no_grad():
        net({"left": pad(left, (0, 4, 20, 0)), "right": pad(right, (0, 4, 20, 0))})  # to 32 x 32
    torch.testing.assert_close(vol, torch.softmax(probe.logits()[-1], 1)[:, :, 20:, :28])
    with pytest.raises(ValueError, match=r"IGEV's volume is not at full resolution"):
        member(T.write_config(tmp_path / "igev.yaml", "IGEV", data["root"], max_disp=D), None,
               repo=T.FAKE_TREE, force=True)


@pytest.mark.skipif(
    os.environ.get("MIDAS_OPENSTEREO_DDP") != "1",
    reason="about 25 s on 2 cores (two fresh interpreters): set MIDAS_OPENSTEREO_DDP=1",
)
@pytest.mark.parametrize("targets", ["cache", "online"])
def test_two_process_ddp_step_with_the_launcher(tree: Path, data: dict[str, Path], tmp_path: Path, targets: str) -> None:
    """Online: every rank loads the members itself and builds its own targets."""
    midas = _midas(data) if targets == "cache" else {"ONLINE_ENSEMBLE": T.fake_ensemble(data, tmp_path, D)}
    cfg = T.write_config(tmp_path / "ddp.yaml", "GwcNet", data["root"], max_disp=D, midas=midas, batch=1)
    start = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "midas_loss.openstereo.train", "--dist_mode", "--midas_cpu", "--midas_force_commit",
         "--midas_data_path", f"SceneFlowDataset={data['root']}", "--cfg_file", str(cfg),
         "--save_root_dir", str(tmp_path / "out")],
        cwd=T.FAKE_TREE, capture_output=True, text=True, timeout=120,
        env={**T.env_with_path(str(Path(__file__).resolve().parent.parent)), "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Loss:" in proc.stdout and (tmp_path / "out" / "GwcNet" / "default" / "ckpt" / "checkpoint_epoch_0.pth").is_file()
    print(f"2-process DDP step: {time.monotonic() - start:.1f} s")
