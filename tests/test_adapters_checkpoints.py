"""Upstream checkpoints as ensemble members: what the patched training scripts save, legacy files,
safe loading and the errors (fake small networks, no upstream checkout)."""

from __future__ import annotations

import argparse
import io
import tarfile
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from test_adapters_capture import D, load, make_repo, pair

from midas_loss.adapters import gwcnet, pcwnet, psmnet
from midas_loss.adapters.upstream import (
    CHECKPOINT_KEYS,
    load_checkpoint,
    load_state_dict,
)

GLUE = {"psmnet": psmnet, "gwcnet": gwcnet, "pcwnet": pcwnet}
MODEL = {"psmnet": {}, "gwcnet": {"model": "gwcnet-g"}, "pcwnet": {"model": "gwcnet-g"}}


def _train_and_save(tmp_path: Path, name: str, loss: str, wrap: bool = True, **save: object) -> tuple[Path, dict]:
    """One training step as the patched ``main.py`` of ``name`` runs it with ``--loss loss``,
    then the checkpoint its epoch loop writes; returns (file, the network's weights)."""
    glue = GLUE[name]
    net, module = load(tmp_path, name)
    model = torch.nn.DataParallel(net) if wrap else net  # the scripts wrap it (PSMNet: with CUDA)
    args = argparse.Namespace(loss=loss, estimator="soft_argmin", preset="paper", midas_logits=False,
                              midas_no_finetune=False)
    adapter = glue.setup(model, args, module=module) if loss != "smoothl1" else None
    optimizer = torch.optim.Adam(model.parameters(), lr=0.001, betas=(0.9, 0.999))
    left, right = pair()
    disp = torch.rand(2, 6, 10) * (D - 2) + 1
    mask = disp < D
    target = torch.stack([torch.ones_like(disp), disp, torch.ones_like(disp)], 1).unsqueeze(1)  # (B, K=1, 3, H, W)
    with glue.cpu_compat(module=module):
        model.train()
        optimizer.zero_grad()
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        if adapter is None:
            value = sum(F.smooth_l1_loss(o[mask], disp[mask]) for o in outs)
        else:
            value = adapter.loss(outs, disp, mask, target if loss == "midas" else None)
        value.backward()
        optimizer.step()
    path = tmp_path / f"checkpoint_{name}_{loss}.tar"
    if name == "psmnet":  # PSMNet's main.py: train() returns loss.data, summed over the epoch
        total_train_loss = 0 + value.data
        data = {"epoch": 1, "state_dict": model.state_dict(), "train_loss": total_train_loss / 1}
    else:  # GwcNet's and PCWNet's main.py
        data = {"epoch": 0, "model": model.state_dict(), "optimizer": optimizer.state_dict()}
    torch.save(data, path, **save)  # type: ignore[arg-type]
    if adapter is not None:
        adapter.remove()
    return path, {k: v.clone() for k, v in net.state_dict().items()}


def _assert_loads(path: Path, name: str, weights: dict, tmp_path: Path) -> None:
    member = GLUE[name].member(path, repo=make_repo(tmp_path / "member", name), maxdisp=D, **MODEL[name])
    got = member.net.state_dict()
    assert got.keys() == weights.keys()
    for k, v in weights.items():
        assert torch.equal(got[k], v), k


@pytest.mark.parametrize("loss", ["smoothl1", "midas", "laplacian"])
@pytest.mark.parametrize("name", ["psmnet", "gwcnet", "pcwnet"])
def test_checkpoints_of_the_patched_training_scripts_load(name: str, loss: str, tmp_path: Path) -> None:
    path, weights = _train_and_save(tmp_path, name, loss)
    torch.load(path, weights_only=True)  # safe loading is enough for what the scripts save
    _assert_loads(path, name, weights, tmp_path)


def test_psmnet_cpu_checkpoint_without_dataparallel(tmp_path: Path) -> None:
    path, weights = _train_and_save(tmp_path, "psmnet", "midas", wrap=False)
    assert not any(k.startswith("module.") for k in torch.load(path, weights_only=True)["state_dict"])
    _assert_loads(path, "psmnet", weights, tmp_path)


@pytest.mark.parametrize("name", ["psmnet", "gwcnet"])
def test_legacy_pickle_format_loads(name: str, tmp_path: Path) -> None:
    path, weights = _train_and_save(tmp_path, name, "smoothl1", _use_new_zipfile_serialization=False)
    with open(path, "rb") as f:
        assert f.read(2) != b"PK"  # not a zip file
    _assert_loads(path, name, weights, tmp_path)


def test_legacy_tar_format_is_refused_with_the_conversion(tmp_path: Path) -> None:
    path = tmp_path / "old.tar"
    with tarfile.open(path, "w") as tar:  # the container of torch < 0.4 files
        info = tarfile.TarInfo("sys_info")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(ValueError, match=r"legacy \.tar container of the first torch releases.*convert it once.*python -c"):
        psmnet.member(path, repo=make_repo(tmp_path, "psmnet"), maxdisp=D)


def test_unsafe_checkpoint_is_refused_and_the_given_conversion_works(tmp_path: Path) -> None:
    path, weights = _train_and_save(tmp_path, "gwcnet", "smoothl1")
    data = torch.load(path, weights_only=True)
    data["args"] = argparse.Namespace(lr=0.001)  # an object safe loading refuses
    torch.save(data, path)
    with pytest.raises(ValueError, match=r"refuses .*Unsupported global.*argparse\.Namespace") as err:
        _assert_loads(path, "gwcnet", weights, tmp_path)
    message = str(err.value)
    code = message.split('python -c "', 1)[1].rsplit('"', 1)[0]
    exec(code, {})  # the one-line conversion of the message
    converted = Path(str(path) + ".converted")
    assert set(torch.load(converted, weights_only=True)) == {"model"}
    _assert_loads(converted, "gwcnet", weights, tmp_path)


def test_no_known_key_lists_the_keys_found(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, "gwcnet")
    torch.save({"epoch": 3, "optimizer": {"state": {}}, "net": {"w": torch.ones(1)}}, tmp_path / "a.ckpt")
    with pytest.raises(ValueError, match=r"holds no state dict under 'model' \(nor 'state_dict'\).*"
                                         r"found the keys 'epoch', 'optimizer', 'net'"):
        gwcnet.member(tmp_path / "a.ckpt", repo=repo, maxdisp=D, model="gwcnet-g")
    # PSMNet's main.py also writes testinformation.tar, which holds only the test loss
    torch.save({"test_loss": torch.tensor(1.5)}, tmp_path / "testinformation.tar")
    with pytest.raises(ValueError, match=r"no state dict under 'state_dict' \(nor 'model'\).*keys 'test_loss'"):
        psmnet.member(tmp_path / "testinformation.tar", repo=make_repo(tmp_path, "psmnet"), maxdisp=D)
    torch.save({"model": [1, 2]}, tmp_path / "b.ckpt")
    with pytest.raises(ValueError, match=r"expected a state dict under 'model'.*found a list"):
        load_state_dict(tmp_path / "b.ckpt", "model")
    assert CHECKPOINT_KEYS == ("state_dict", "model")


def test_either_known_key_and_bare_state_dicts_load(tmp_path: Path) -> None:
    path, weights = _train_and_save(tmp_path, "gwcnet", "smoothl1")
    sd = torch.load(path, weights_only=True)["model"]
    torch.save({"state_dict": sd}, tmp_path / "other_key.tar")
    torch.save(sd, tmp_path / "bare.tar")
    for f in ("other_key.tar", "bare.tar"):
        _assert_loads(tmp_path / f, "gwcnet", weights, tmp_path)


def test_weights_that_do_not_fit_are_named(tmp_path: Path) -> None:
    path, _ = _train_and_save(tmp_path, "gwcnet", "smoothl1")
    sd = torch.load(path, weights_only=True)["model"]
    first = next(iter(sd))
    sd["module.extra.weight"] = sd.pop(first)
    torch.save({"model": sd}, path)
    with pytest.raises(ValueError, match=rf"do not fit this GwcNet network: 1 missing keys \({first[len('module.'):]}\); "
                                         r"1 unexpected keys \(extra.weight\)"):
        _assert_loads(path, "gwcnet", {}, tmp_path)


def test_files_that_are_not_checkpoints(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="checkpoint: expected a file"):
        load_checkpoint(tmp_path / "missing.tar")
    (tmp_path / "junk.tar").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a torch checkpoint"):
        load_checkpoint(tmp_path / "junk.tar")
    (tmp_path / "empty.tar").write_bytes(b"")
    with pytest.raises(ValueError, match=r"torch\.load cannot read .*empty\.tar"):
        load_checkpoint(tmp_path / "empty.tar")
    path, _ = _train_and_save(tmp_path, "gwcnet", "smoothl1")
    (tmp_path / "cut.ckpt").write_bytes(path.read_bytes()[:1000])  # a truncated zip file
    with pytest.raises(ValueError, match=r"torch\.load cannot read .*cut\.ckpt"):
        load_checkpoint(tmp_path / "cut.ckpt")
