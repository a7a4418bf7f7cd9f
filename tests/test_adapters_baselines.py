"""The paper's baselines in the patched scripts: ``--loss adl`` and ``--loss distill
--distill-method kd|average|entropy|confidence`` (fake repositories, tiny images; the opt-in
tests/test_adapters_upstream*.py run them in the real checkouts).

Each flag and each refusal, then a training step through each adapter: ADL's target built from
the crop's label in the loss and trained with ``MixtureLaplacianCE(normalize=False)``, and the
dense distillation targets the frozen members build in the step, trained with
``DistributionCE``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from test_adapters_capture import D, load
from test_adapters_online import CROP, GLUE, _args, _samples, _spec
from torch.utils.data import default_collate

from midas_loss import (
    ADLTarget,
    DistillationTarget,
    DistributionCE,
    MidasTarget,
    MixtureLaplacianCE,
    OnlineTarget,
    adl_target,
)
from midas_loss.adapters.baselines import (
    DISTILLATION_METHODS,
    ONLINE_LOSSES,
    TARGET_LOSSES,
    dense_target_bytes,
)
from midas_loss.adapters.heads import LAYOUTS, LOSSES, pair_volumes, residual_loss
from midas_loss.adapters.patching import patch_files
from midas_loss.adapters.repositories import REPOSITORIES
from midas_loss.adapters.training import TrainingAdapter
from midas_loss.io.images import image_to_tensor


def _refused(name: str, tmp_path: Path, **flags: object) -> str:
    messages: list[str] = []
    with pytest.raises(ValueError) as info:
        GLUE[name].check_args(_args(name, tmp_path, **flags), messages.append)
    assert messages == [str(info.value)]  # handed to the parser first (parser.error exits)
    return messages[0]


def _ok(name: str, tmp_path: Path, **flags: object) -> None:
    GLUE[name].check_args(_args(name, tmp_path, **flags))


@pytest.mark.parametrize("name", sorted(GLUE))
def test_adl_takes_its_target_from_the_label_alone(name: str, tmp_path: Path) -> None:
    msg = _refused(name, tmp_path, loss="adl", midas_cache="c")
    assert msg == (
        "--midas-cache: --loss adl builds its target from each crop's label in the loss, as the ADL "
        "release does, and reads no cache; expected no --midas-cache, got --midas-cache c"
    )
    msg = _refused(name, tmp_path, loss="adl", midas_online="e.py:m")
    assert msg == (
        "--midas-online: --loss adl builds its target from each crop's label in the loss, as the ADL "
        "release does, and runs no ensemble member; expected no --midas-online, got --midas-online e.py:m"
    )
    assert "--preset: only --loss midas reads it, got --loss adl" in _refused(name, tmp_path, loss="adl", preset="paper")
    assert "--midas-online-margin: only --midas-online uses it" in _refused(name, tmp_path, loss="adl", midas_online_margin=4)
    for flags in ({}, {"midas_logits": True}, {"estimator": "dme"}, {"midas_no_finetune": True}):
        _ok(name, tmp_path, loss="adl", **flags)
    if name != "psmnet":  # any data set with a label: KITTI too
        _ok(name, tmp_path, loss="adl", dataset="kitti")
    else:
        assert _refused(name, tmp_path, loss="adl", model="basic").startswith("--model basic: the adapter captures")


@pytest.mark.parametrize("name", sorted(GLUE))
def test_distill_needs_the_members_online_and_a_method(name: str, tmp_path: Path) -> None:
    mb = dense_target_bytes(D) / 1e6
    msg = _refused(name, tmp_path, loss="distill", distill_method="kd")
    assert msg == (
        "--loss distill: expected --midas-online ENSEMBLE_SPEC (it trains on dense targets (B, D, H, W), D values "
        f"per pixel ({mb:.0f} MB in float32 for one 540x960 SceneFlow image at D = {D}), which no cache holds: "
        "the members build them in the training step), got no --midas-online"
    )
    msg = _refused(name, tmp_path, loss="distill", distill_method="kd", midas_cache="c")
    assert "--midas-cache: --loss distill trains on dense targets (B, D, H, W)" in msg
    assert msg.endswith("expected --midas-online ENSEMBLE_SPEC instead, got --midas-cache c")
    assert _refused(name, tmp_path, loss="distill", midas_online="e.py:m") == (
        "--loss distill: expected --distill-method {kd,average,entropy,confidence} (how the members' "
        "distributions are fused), got no --distill-method"
    )
    for loss in ("midas", "laplacian", "adl", "smoothl1"):
        flags = {"midas_cache": "c"} if loss == "midas" else {}
        assert _refused(name, tmp_path, loss=loss, distill_method="average", **flags) == (
            f"--distill-method: only --loss distill uses it, got --loss {loss} (drop --distill-method or pass --loss distill)"
        )
    assert "--distill-method: expected one of kd, average, entropy, confidence, got 'mean'" in _refused(
        name, tmp_path, loss="distill", distill_method="mean", midas_online="e.py:m"
    )
    assert "--preset: only --loss midas reads it, got --loss distill" in _refused(
        name, tmp_path, loss="distill", distill_method="kd", midas_online="e.py:m", preset="official"
    )
    assert "--midas-online: only --loss midas and --loss distill read it, got --loss laplacian" in _refused(
        name, tmp_path, loss="laplacian", midas_online="e.py:m"
    )
    for method in DISTILLATION_METHODS:
        _ok(name, tmp_path, loss="distill", distill_method=method, midas_online="e.py:m",
            midas_online_margin=4, midas_online_precision="bf16", midas_logits=True)
    if name != "psmnet":
        assert _refused(name, tmp_path, loss="distill", distill_method="kd", midas_online="e.py:m", dataset="kitti") == (
            "--dataset: --loss distill builds online targets from the sceneflow data set only (expected "
            "--dataset sceneflow), got --dataset kitti"
        )
    assert abs(dense_target_bytes(192) / 1e6 - 398.1) < 0.1  # one SceneFlow image at D = 192


def _adl_disp(b: int, h: int, w: int) -> torch.Tensor:
    """Two depth layers, their edge moving along the rows (ADL's 1x9 window sees both near it,
    one elsewhere), and some invalid labels."""
    g = torch.Generator().manual_seed(5)
    cols = torch.arange(w).view(1, 1, w)
    edge = (w // 2 + torch.arange(h) % 3).view(1, h, 1)
    disp = torch.where(cols < edge, torch.tensor(2.2), torch.tensor(5.6)).expand(b, h, w).clone()
    disp = disp + 0.3 * torch.rand(b, h, w, generator=g)
    disp[0, 0, :3] = 0.0
    disp[-1, 1, 2:4] = D + 1.0
    disp[1, 2] = 0.0  # one valid label among invalid ones: ADL's weights sum to 0.8 there
    disp[1, 2, w // 2] = 3.0
    return disp


@pytest.mark.parametrize("name", sorted(GLUE))
def test_training_step_with_adl(name: str, tmp_path: Path) -> None:
    glue, layout = GLUE[name], LAYOUTS[name]
    args = _args(name, tmp_path, loss="adl", midas_logits=name == "pcwnet")
    glue.check_args(args)
    net, module = load(tmp_path / "student", name)
    model = torch.nn.DataParallel(net)
    adapter = glue.setup(model, args, module=module)
    assert adapter.online is None and isinstance(adapter.label_target, ADLTarget)
    assert adapter.label_target.num_bins == D and adapter.label_target.hparams["target"] == "adl"
    _, left, right, _ = _samples()
    disp = _adl_disp(2, *CROP)
    mask = layout.upstream_mask(disp, D)
    assert adapter.target(None, disp) is None  # nothing to build before the forward: the loss does
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    with glue.cpu_compat(module=module):
        model.train()
        optimizer.zero_grad()
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        recorded = adapter.capture.logits() if args.midas_logits else adapter.capture.volumes()
        vols = pair_volumes(layout, recorded)
        target = adl_target(disp, D)
        sums = target[:, :, 0].sum(1)[mask & (disp > 0)]
        assert (sums - 0.8).abs().min() < 1e-6 and (sums - 1).abs().min() < 1e-6  # 0.8: not a distribution
        want = MixtureLaplacianCE(D, weights=layout.volume_weights, from_logits=args.midas_logits,
                                  normalize=False)(vols, target, disp, mask)
        other = MixtureLaplacianCE(D, weights=layout.volume_weights, from_logits=args.midas_logits)(vols, target, disp, mask)
        if layout.residual:
            want = residual_loss(layout, outs, disp, mask, want)
            other = residual_loss(layout, outs, disp, mask, other)
        loss = adapter.loss(outs, disp, mask)
        torch.testing.assert_close(loss, want)
        assert not torch.allclose(loss, other)  # the release's normalisation, not MIDAS's
        loss.backward()
        optimizer.step()
        assert torch.isfinite(loss) and adapter.capture.count() == 0
        assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
        # a given target is used as it is: the same loss as the one built in the loss
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        given = adapter.loss(outs, disp, mask, target)
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        torch.testing.assert_close(given, adapter.loss(outs, disp, mask), rtol=0, atol=0)
    adapter.remove()


@pytest.mark.parametrize("method", DISTILLATION_METHODS)
@pytest.mark.parametrize("name", sorted(GLUE))
def test_training_step_with_distillation(name: str, method: str, tmp_path: Path) -> None:
    glue, layout = GLUE[name], LAYOUTS[name]
    args = _args(name, tmp_path, loss="distill", distill_method=method, midas_online=_spec(tmp_path, name))
    glue.check_args(args)
    net, module = load(tmp_path / "student", name)
    model = torch.nn.DataParallel(net)
    adapter = glue.setup(model, args, module=module)
    online = adapter.online
    assert isinstance(online, OnlineTarget) and len(online.members) == 2
    assert isinstance(online.target, DistillationTarget) and online.target.hparams["target"] == method
    members = list(online.members)
    entries, left, right, disp = _samples()
    batch = default_collate([(left[i], right[i], disp[i], e) for i, e in enumerate(entries)])
    mask = layout.upstream_mask(disp, D)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    with glue.cpu_compat(module=module):
        model.train()
        target = adapter.target(batch[3], disp)  # before the student's forward
        assert target.shape == (2, D, *CROP) and not target.requires_grad
        torch.testing.assert_close(target.sum(1), torch.ones(2, *CROP))
        lefts = torch.stack([image_to_tensor(e["left"].numpy()) for e in entries])
        rights = torch.stack([image_to_tensor(e["right"].numpy()) for e in entries])
        crops = [tuple(e["crop"].tolist()) for e in entries]
        ref_target = OnlineTarget(members, num_bins=D, target=DistillationTarget(method))(lefts, rights, disp, crops)
        torch.testing.assert_close(target, ref_target, rtol=0, atol=0)
        optimizer.zero_grad()
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        vols = pair_volumes(layout, adapter.capture.volumes())
        want = DistributionCE(D, weights=layout.volume_weights)(vols, target, disp, mask)
        if layout.residual:
            want = residual_loss(layout, outs, disp, mask, want)
        loss = adapter.loss(outs, disp, mask, target)
        torch.testing.assert_close(loss, want)
        loss.backward()
        optimizer.step()
        assert torch.isfinite(loss)
        assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
        assert all(not p.requires_grad and p.grad is None for m in members for p in m.parameters())
        # the entries handed to loss() directly build the same target after the forward
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        direct = adapter.loss(outs, disp, mask, batch[3])
        outs = [o.reshape(disp.shape) for o in model(left, right)]
        torch.testing.assert_close(direct, adapter.loss(outs, disp, mask, target), rtol=0, atol=0)
    adapter.remove()


def test_the_adapter_refuses_builders_of_another_kind(tmp_path: Path) -> None:
    net, module = load(tmp_path / "student", "gwcnet")
    layout = LAYOUTS["gwcnet"]

    def make(**kwargs: object) -> TrainingAdapter:
        return TrainingAdapter(net, layout, module, "disparity_regression", "function", **kwargs)  # type: ignore[arg-type]

    dense = OnlineTarget([torch.nn.Identity()], num_bins=D, target=DistillationTarget("kd"))
    params = OnlineTarget([torch.nn.Identity()], num_bins=D, target=MidasTarget())
    with pytest.raises(ValueError, match=r"online: loss='distill' needs the OnlineTarget of the members"):
        make(loss="distill")
    with pytest.raises(ValueError, match=r"online: loss='distill' trains on dense targets, got an OnlineTarget building params targets \(MidasTarget\)"):
        make(loss="distill", online=params)
    with pytest.raises(ValueError, match=r"online: loss='midas' trains on params targets, got an OnlineTarget building dense targets"):
        make(loss="midas", online=dense)
    with pytest.raises(ValueError, match=r"online: only loss='midas' and loss='distill' use an online target, got loss='adl'"):
        make(loss="adl", online=dense)
    with pytest.raises(ValueError, match=r"label_target: only loss='adl' builds its target from the label, got loss='midas'"):
        make(loss="midas", label_target=ADLTarget(D))
    with pytest.raises(ValueError, match=r"target_module: loss='adl' trains on parameters built from the label alone \(ADLTarget\), got MidasTarget"):
        make(loss="adl", label_target=MidasTarget())
    adapter = make(loss="adl", label_target=ADLTarget(D + 2))
    net.train()
    left, right = _samples()[1:3]
    outs = net(left, right)
    with pytest.raises(ValueError, match=rf"target_module: expected a target of the student's D = {D} bins, got ADLTarget\(num_bins={D + 2}\)"):
        adapter.loss(outs, torch.full((2, *CROP), 3.0), None)
    adapter.remove()
    default = make(loss="adl")  # no module: ADLTarget with the student's D, the release's settings
    outs = net(left, right)
    disp = _adl_disp(2, *CROP)
    vols = pair_volumes(layout, default.capture.volumes())
    want = MixtureLaplacianCE(D, weights=layout.volume_weights, normalize=False)(vols, adl_target(disp, D), disp, layout.upstream_mask(disp, D))
    torch.testing.assert_close(default.loss(outs, disp, None), want)
    default.remove()


def test_setup_refuses_distillation_without_members(tmp_path: Path) -> None:
    net, module = load(tmp_path / "student", "gwcnet")
    messages: list[str] = []
    with pytest.raises(ValueError, match=r"--loss distill: expected --midas-online ENSEMBLE_SPEC"):
        GLUE["gwcnet"].setup(net, _args("gwcnet", tmp_path, loss="distill", distill_method="kd"), module=module,
                             error=messages.append)
    assert messages and messages[0].startswith("--loss distill: expected --midas-online")
    with pytest.raises(ValueError, match=r"--distill-method: expected one of kd, average, entropy, confidence with --loss distill, got None"):
        GLUE["gwcnet"].setup(net, _args("gwcnet", tmp_path, loss="distill", midas_online=_spec(tmp_path, "gwcnet")),
                             module=module)


def test_one_list_of_losses_in_the_code_the_flags_and_the_patches() -> None:
    assert TARGET_LOSSES == ("midas", "adl", "distill") and set(ONLINE_LOSSES) <= set(TARGET_LOSSES)
    assert set(TARGET_LOSSES) <= set(LOSSES)
    choices = ", ".join(repr(x) for x in ("smoothl1", *LOSSES))
    methods = ", ".join(repr(x) for x in DISTILLATION_METHODS)
    for name, repo in REPOSITORIES.items():
        assert any(f.startswith(f"--loss {{{','.join(('smoothl1', *LOSSES))}}}") for f in repo.flags)
        assert any(f.startswith(f"--distill-method {{{','.join(DISTILLATION_METHODS)}}}") for f in repo.flags)
        (patch,) = patch_files(name)
        text = patch.read_bytes().decode().replace("\r\n", "\n")
        added = [x[1:] for x in text.splitlines() if x.startswith("+") and not x.startswith("+++")]
        assert f"parser.add_argument('--loss', default='smoothl1', choices=[{choices}])" in added
        line = next(x for x in added if x.startswith("parser.add_argument('--distill-method', "))
        assert f"default=None, choices=[{methods}]" in line
        # the members' (or the cache's) target before the forward for the online losses; ADL's in the loss
        assert sum(f"if args.loss in {ONLINE_LOSSES!r}:" in x for x in added) == 1
        assert "if args.loss == 'midas'" not in text


def test_a_cache_of_adl_targets_is_refused_by_loss_midas(tmp_path: Path) -> None:
    """``midas-loss generate --target adl`` caches hold ADL's parameters: ``--loss midas`` would
    train them normalised; the start-up check names them (``--loss adl`` needs no cache)."""
    import numpy as np

    from midas_loss.adapters import target_file
    from midas_loss.io import save_target

    cache, rels = tmp_path / "cache", ["disparity/TRAIN/A/0000/left/0006.pfm", "disparity/TRAIN/A/0000/left/0007.pfm"]
    for rel, settings in zip(rels, ({"target": "adl", "preset": None}, {"preset": "paper", "target_algorithm": 2}), strict=True):
        save_target(target_file(cache, rel), np.zeros((1, 3, 4, 6), np.float32), {"num_bins": 192, "settings": settings})
    args = _args("gwcnet", tmp_path, midas_cache=str(cache), maxdisp=192, preset="paper")
    messages: list[str] = []
    with pytest.raises(ValueError, match="the cache does not fit this run"):
        GLUE["gwcnet"].check_cache(args, rels, error=messages.append)
    assert (
        f"--midas-cache: expected cached 'midas' targets, but 1 file(s) hold 'adl' targets (written by midas-loss "
        f"generate --list LIST --root DATAPATH --target adl, e.g. {target_file(cache, rels[0])})"
    ) in messages[0]
    lines: list[str] = []
    report = GLUE["gwcnet"].check_cache(args, rels[1:], echo=lines.append)  # MIDAS's file (no target named) fits
    assert report is not None and report.targets == {"midas": (target_file(cache, rels[1]),)} and lines
