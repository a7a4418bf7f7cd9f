"""``--midas-online``: MIDAS targets built in the training step of the patched scripts (fake
repositories, tiny images; tests/test_adapters_upstream_online.py runs the real checkouts)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch
from test_adapters_capture import D, load, make_repo
from torch.utils.data import default_collate

from midas_loss import MidasTarget, OnlineTarget
from midas_loss.adapters import collate, gwcnet, online_sample, pcwnet, psmnet
from midas_loss.adapters.online import ONLINE_OPTIONS
from midas_loss.adapters.patching import patch_files
from midas_loss.io.images import image_to_tensor

GLUE = {"psmnet": psmnet, "gwcnet": gwcnet, "pcwnet": pcwnet}
MODEL = {"psmnet": "", "gwcnet": ", model='gwcnet-g'", "pcwnet": ", model='gwcnet-g'"}
H, W, CROP = 12, 40, (8, 16)


def _spec(tmp_path: Path, name: str, maxdisp: int = D) -> str:
    """An ensemble file of two randomly initialised upstream members of the fake ``name``."""
    repo = make_repo(tmp_path / "members", name)
    path = tmp_path / "ensemble.py"
    path.write_text(
        "import torch\n"
        f"from midas_loss.adapters import {name}\n"
        "def members():\n"
        "    out = []\n"
        "    for seed in (1, 2):\n"
        "        torch.manual_seed(seed)\n"
        f"        out.append({name}.member(None, repo={str(repo)!r}, maxdisp={maxdisp}{MODEL[name]}))\n"
        "    return out\n"
    )
    return f"{path}:members"


def _args(name: str, tmp_path: Path, **flags: object) -> argparse.Namespace:
    base: dict[str, object] = {
        "loss": "midas", "midas_cache": None, "midas_online": None, "preset": None,
        "midas_logits": False, "estimator": "soft_argmin", "maxdisp": D, "midas_no_finetune": False,
    }
    base.update({"model": "stackhourglass", "savemodel": str(tmp_path)} if name == "psmnet" else
                {"model": "gwcnet-gc", "dataset": "sceneflow"})
    base.update(flags)
    return argparse.Namespace(**base)


def _samples(b: int = 2) -> tuple[list[dict[str, torch.Tensor]], torch.Tensor, torch.Tensor, torch.Tensor]:
    """What a patched dataset yields for ``b`` samples: the online entries, the student's
    (normalised) crops and the crops' label."""
    rng = np.random.default_rng(0)
    entries, lefts, rights, disps = [], [], [], []
    for i in range(b):
        left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        right = np.roll(left, -3, 1)
        disp = np.full((H, W), 3.0, np.float32) + rng.random((H, W), dtype=np.float32)
        y0, x0 = i * 2, 10 + 7 * i
        h, w = CROP
        entries.append(online_sample(left, right, (y0, x0, h, w)))
        lefts.append(image_to_tensor(left[y0 : y0 + h, x0 : x0 + w]))
        rights.append(image_to_tensor(right[y0 : y0 + h, x0 : x0 + w]))
        disps.append(torch.from_numpy(disp[y0 : y0 + h, x0 : x0 + w]))
    return entries, torch.stack(lefts), torch.stack(rights), torch.stack(disps)


@pytest.mark.parametrize("name", sorted(GLUE))
def test_training_step_with_online_targets(name: str, tmp_path: Path) -> None:
    glue = GLUE[name]
    args = _args(name, tmp_path, midas_online=_spec(tmp_path, name))
    glue.check_args(args)
    net, module = load(tmp_path / "student", name)
    model = torch.nn.DataParallel(net)
    adapter = glue.setup(model, args, module=module)
    assert isinstance(adapter.online, OnlineTarget) and len(adapter.online.members) == 2
    members = list(adapter.online.members)
    entries, left, right, disp = _samples()
    batch = default_collate([(left[i], right[i], disp[i], e) for i, e in enumerate(entries)])
    assert torch.equal(collate([(left[i], right[i], disp[i], e) for i, e in enumerate(entries)])[3]["crop"],
                       batch[3]["crop"])  # the adapters' collate leaves the online entries alone
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    with glue.cpu_compat(module=module):
        model.train()
        target = adapter.target(batch[3], disp)  # in the step, before the student's forward
        assert target.shape[0] == 2 and target.shape[2:] == (3, *CROP) and not target.requires_grad
        # the members ran on the uncropped (normalised) images around each crop
        full = torch.stack([image_to_tensor(e["left"].numpy()) for e in entries])
        full_r = torch.stack([image_to_tensor(e["right"].numpy()) for e in entries])
        crops = [tuple(e["crop"].tolist()) for e in entries]
        want = OnlineTarget(members, num_bins=D, target=MidasTarget())(full, full_r, disp, crops)
        assert torch.equal(target, want)
        assert not torch.equal(target, adapter.online(left, right, disp))  # not the crop alone
        optimizer.zero_grad()
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        loss = adapter.loss(outs, disp, disp < D, target)
        loss.backward()
        optimizer.step()
        assert torch.isfinite(loss)
        assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
        assert all(not p.requires_grad and p.grad is None for m in members for p in m.parameters())
        assert all(not m.training for m in members)
        assert not any(p is q for p in model.parameters() for m in members for q in m.parameters())
        # the entries handed to loss() directly build the same target after the forward
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        direct = adapter.loss(outs, disp, disp < D, batch[3])
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        assert torch.equal(direct, adapter.loss(outs, disp, disp < D, target))
    adapter.remove()


def test_cache_and_online_exclude_each_other(tmp_path: Path) -> None:
    for name, glue in GLUE.items():
        messages: list[str] = []
        with pytest.raises(ValueError, match="cached and online targets exclude each other"):
            glue.check_args(_args(name, tmp_path, midas_cache="c", midas_online="e.py:m"), messages.append)
        assert "expected --midas-cache DIR or --midas-online ENSEMBLE_SPEC, got --midas-cache c --midas-online e.py:m" in messages[0]
        with pytest.raises(ValueError, match=r"--midas-online: only --loss midas and --loss distill read it, got --loss laplacian"):
            glue.check_args(_args(name, tmp_path, loss="laplacian", midas_online="e.py:m"))
        with pytest.raises(ValueError, match=r"or --midas-online ENSEMBLE_SPEC .*got neither"):
            glue.check_args(_args(name, tmp_path))
        args = _args(name, tmp_path, midas_online="e.py:m", preset="official")
        glue.check_args(args)
        assert args.preset == "official"
    with pytest.raises(ValueError, match="--dataset: --loss midas builds online targets from the sceneflow data set only"):
        gwcnet.check_args(_args("gwcnet", tmp_path, midas_online="e.py:m", dataset="kitti"))


def test_bad_spec_and_other_bins_are_refused(tmp_path: Path) -> None:
    net, module = load(tmp_path / "student", "gwcnet")
    messages: list[str] = []
    with pytest.raises(ValueError, match=r"--midas-online: ensemble: file 'missing.py' of spec"):
        gwcnet.setup(net, _args("gwcnet", tmp_path, midas_online="missing.py:m"), module=module, error=messages.append)
    assert messages and messages[0].startswith("--midas-online: ensemble:")
    adapter = gwcnet.setup(net, _args("gwcnet", tmp_path, midas_online=_spec(tmp_path, "gwcnet", maxdisp=D + 4)),
                           module=module)
    entries, _, _, disp = _samples()
    with pytest.raises(ValueError, match=rf"members: expected D = {D} bins \(the student's\), got {D + 4}"):
        adapter.target(default_collate(entries), disp)
    with pytest.raises(ValueError, match="target: --midas-online expects the dataset's entries"):
        adapter.target(torch.zeros(2, 1, 3, *CROP), disp)
    with pytest.raises(ValueError, match=r"target: expected the --midas-online entries \['left', 'right', 'crop'\]"):
        adapter.target({"left": torch.zeros(1)}, disp)
    adapter.remove()
    cached = gwcnet.setup(net, _args("gwcnet", tmp_path, midas_cache="c"), module=module)
    with pytest.raises(ValueError, match="the dataset gave --midas-online entries, but the adapter was set up without"):
        cached.target(default_collate(entries), disp)
    t = torch.zeros(2, 1, 3, *CROP)
    assert cached.target(t, disp) is t and cached.target(None, disp) is None
    cached.remove()


def test_online_options_reach_online_target(tmp_path: Path) -> None:
    net, module = load(tmp_path / "student", "gwcnet")
    spec = _spec(tmp_path, "gwcnet")
    flags = {"midas_online_margin": 4, "midas_online_precision": "bf16", "midas_online_target_batch": 1}
    adapter = gwcnet.setup(net, _args("gwcnet", tmp_path, midas_online=spec, **flags), module=module)
    online = adapter.online
    assert online is not None and (online.margin, online.precision, online.target_batch_size) == (4, "bf16", 1)
    adapter.remove()
    plain = gwcnet.setup(net, _args("gwcnet", tmp_path, midas_online=spec), module=module)
    assert plain.online is not None and (plain.online.margin, plain.online.target_batch_size) == (16, None)
    plain.remove()
    with pytest.raises(ValueError, match=r"--midas-online-target-batch: expected"):
        gwcnet.setup(net, _args("gwcnet", tmp_path, midas_online=spec, midas_online_target_batch=0), module=module)
    with pytest.raises(ValueError, match=r"--midas-online-margin: only --midas-online uses it, got it without"):
        gwcnet.check_args(_args("gwcnet", tmp_path, midas_cache="c", midas_online_margin=8))


def test_online_sample() -> None:
    left = np.zeros((6, 9, 3), np.uint8)
    s = online_sample(left, left + 1, (1, 2, 4, 5))
    assert s["left"].dtype == torch.uint8 and s["left"].shape == (6, 9, 3) and s["crop"].tolist() == [1, 2, 4, 5]
    with pytest.raises(ValueError, match=r"window: expected a crop inside the 6x9 image, got \(3, 2, 4, 5\)"):
        online_sample(left, left, (3, 2, 4, 5))
    with pytest.raises(ValueError, match=r"right: expected the size of left"):
        online_sample(left, left[:5], (0, 0, 4, 5))
    with pytest.raises(ValueError, match=r"left: expected an RGB image \(H, W, 3\), got shape \(6, 9\)"):
        online_sample(left[..., 0], left, (0, 0, 4, 5))


@pytest.mark.parametrize("name", sorted(GLUE))
def test_shipped_patches_build_online_targets_before_the_forward(name: str) -> None:
    (patch,) = patch_files(name)
    text = patch.read_bytes().decode().replace("\r\n", "\n")
    assert "+parser.add_argument('--midas-online', default=None, metavar='ENSEMBLE_SPEC'" in text
    for flag in ONLINE_OPTIONS:  # every option the adapter reads, default None (not given)
        line = next((x for x in text.splitlines() if x.startswith(f"+parser.add_argument('{flag}', ")), "")
        assert "default=None" in line, flag
    assert "setup(model, args, error=parser.error)" in text
    assert "online_sample(" in text and "midas.target(" in text
