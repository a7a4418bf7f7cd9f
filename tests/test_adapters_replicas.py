"""The adapter loss under ``nn.DataParallel``: each replica's part on its own device.

``DataParallel`` refuses CPU devices (``replicate``/``scatter``/``parallel_apply`` raise), so on the
CPU the replicas are simulated as far as the capture sees them: one thread per fake device, each on
its slice of the batch (uneven, as ``DataParallel`` scatters 5 rows over 3 devices), with the
capture's device key replaced by the thread's fake index. The real ``nn.DataParallel`` is used
where it runs on the CPU (no GPU: it calls the module directly), and the multi-GPU test runs only
with two or more CUDA devices.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from test_adapters_capture import ThreadedReplicas, fake_device_key, load, pair
from torch import nn

from midas_loss import (
    DistillationTarget,
    DistributionCE,
    MixtureLaplacianCE,
    OnlineTarget,
    adl_target,
)
from midas_loss.adapters import GWCNET_LAYOUT, PCWNET_LAYOUT, replica_loss
from midas_loss.adapters import capture as capture_mod
from midas_loss.adapters import loss as loss_mod
from midas_loss.adapters.training import TrainingAdapter

D = 8
def _labels(b: int, h: int, w: int, seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Disparities (some outside 0 < d < D) and targets: a label slot, a second mode, pixels
    without any weight (invalid for both presets) and weights summing to 0.5 (invalid for the
    official preset's sum test)."""
    g = torch.Generator().manual_seed(seed)
    disp = torch.rand(b, h, w, generator=g) * (D + 2) - 1
    params = torch.zeros(b, 2, 3, h, w)
    params[:, 0, 0], params[:, 0, 1], params[:, 0, 2] = 0.7, disp.clamp(0, D - 1), 0.9
    params[:, 1, 0], params[:, 1, 2] = 0.3, 1.5
    params[:, 1, 1] = torch.rand(b, h, w, generator=g) * (D - 1)
    params[0, :, 0, :2] = 0
    params[-1, :, 0, 3:5] *= 0.5
    return disp, params


def _dense(b: int, h: int, w: int, seed: int = 4) -> torch.Tensor:
    """A dense target (B, D, H, W): distributions, and pixels without mass (left out)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.softmax(torch.randn(b, D, h, w, generator=g) * 2, 1)
    t[0, :, 0, :3] = 0
    return t


def _step(model: nn.Module, net: nn.Module, module: object, layout: object, **kwargs: object) -> tuple[float, list[torch.Tensor]]:
    left, right = pair(b=5, h=4, w=8)
    disp, params = _labels(5, 4, 8)
    mask = layout.upstream_mask(disp, D)  # type: ignore[attr-defined]
    target: torch.Tensor | None = params
    if kwargs.get("loss") == "distill":  # a dense target as the members' would be (they do not run here)
        kwargs = {**kwargs, "online": OnlineTarget([nn.Identity()], num_bins=D, target=DistillationTarget("entropy"))}
        target = _dense(5, 4, 8)
    elif kwargs.get("loss") == "adl":  # built by each replica from its rows of the label
        target = None
    ad = TrainingAdapter(model, layout, module, "disparity_regression", "function", **kwargs)  # type: ignore[arg-type]
    net.zero_grad()
    loss = ad.loss(model(left, right), disp, mask, target)
    loss.backward()
    ad.remove()
    return float(loss.detach()), [p.grad.clone() for p in net.parameters()]


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("gwcnet", {"loss": "midas", "preset": "paper"}),
        ("gwcnet", {"loss": "midas", "preset": "official"}),
        ("pcwnet", {"loss": "laplacian", "from_logits": True}),
        ("gwcnet", {"loss": "adl"}),
        ("pcwnet", {"loss": "adl", "from_logits": True}),
        ("gwcnet", {"loss": "distill"}),
        ("pcwnet", {"loss": "distill"}),
    ],
)
def test_per_replica_loss_equals_the_single_device_loss(
    name: str, kwargs: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Same loss and gradients as one device; each replica's CE runs on its own rows only (the
    target arrives sliced), never on the gathered batch."""
    net, module = load(tmp_path, name)
    net.train()
    layout = {"gwcnet": GWCNET_LAYOUT, "pcwnet": PCWNET_LAYOUT}[name]
    if name == "pcwnet":
        from midas_loss.adapters import pcwnet

        monkeypatch.setattr(module, "warp", pcwnet.warp)
    ref, ref_grads = _step(net, net, module, layout, **kwargs)
    seen: list[tuple[int, int]] = []
    real = loss_mod.volume_loss

    def spy(lay: object, vols: list[torch.Tensor], d: torch.Tensor, m: torch.Tensor, t: torch.Tensor | None, **kw: object) -> torch.Tensor:
        seen.append((vols[0].shape[0], -1 if t is None else t.shape[0]))
        return real(lay, vols, d, m, t, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(loss_mod, "volume_loss", spy)
    monkeypatch.setattr(capture_mod, "_device_key", fake_device_key)
    got, grads = _step(ThreadedReplicas(net, devices=3, serial=True), net, module, layout, **kwargs)
    assert seen == [(n, -1 if kwargs["loss"] == "laplacian" else n) for n in (2, 2, 1)]
    assert abs(got - ref) <= 1e-6 * abs(ref)
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_count_follows_the_loss_rule() -> None:
    """The valid-pixel count is the denominator of the library's mean (both presets)."""
    from midas_loss.losses import mixture_laplacian_ce

    disp, params = _labels(2, 4, 6)
    vols = [torch.softmax(torch.randn(2, D, 4, 6), 1)]
    mask = torch.ones_like(disp, dtype=torch.bool)
    mask[1, 0] = False
    for preset in ("paper", "official"):
        total = mixture_laplacian_ce(vols, params, disp, mask, preset=preset, reduction="sum")
        mean = mixture_laplacian_ce(vols, params, disp, mask, preset=preset)
        n = loss_mod.valid_count(vols, disp, mask, params, loss="midas", preset=preset)
        assert 0 < int(n) < disp.numel()
        torch.testing.assert_close(total / n, mean)
    assert int(loss_mod.valid_count(vols, disp, mask, None, loss="laplacian", preset="paper")) == int(
        (mask & (disp > 0) & (disp < D)).sum()
    )
    # the baselines: ADL's target (unnormalised weights) and a dense target
    for loss, target, criterion in (
        ("adl", adl_target(disp, D), MixtureLaplacianCE(D, normalize=False, reduction="sum")),
        ("distill", _dense(2, 4, 6), DistributionCE(D, reduction="sum")),
    ):
        n = loss_mod.valid_count(vols, disp, mask, target, loss=loss, preset="paper")
        assert 0 < int(n) < disp.numel()
        mean = MixtureLaplacianCE(D, normalize=False) if loss == "adl" else DistributionCE(D)
        torch.testing.assert_close(criterion(vols, target, disp, mask) / n, mean(vols, target, disp, mask))


def test_replicas_must_cover_the_batch() -> None:
    vols = [torch.softmax(torch.randn(2, D, 3, 4), 1) for _ in range(4)]
    disp, params = _labels(5, 3, 4)
    outs = [torch.zeros(5, 3, 4)] * 4
    with pytest.raises(ValueError, match=r"disp: expected the batch the replicas ran on \(2 \+ 2 = 4 rows\), got 5"):
        replica_loss(GWCNET_LAYOUT, [(("cuda", 0), vols), (("cuda", 1), vols)], outs, disp, None, params)


def test_dme_is_estimated_per_replica(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from midas_loss.estimators import dme

    net, module = load(tmp_path, "gwcnet")
    net.eval()
    left, right = pair(b=3)
    with torch.no_grad():
        ref_out = net(left, right)[-1]
    ad = TrainingAdapter(net, GWCNET_LAYOUT, module, "disparity_regression", "function", loss="smoothl1", estimator="dme")
    with torch.no_grad():
        net(left, right)
        ref = dme(ad.capture.volumes()[-1])
    ad.remove()
    monkeypatch.setattr(capture_mod, "_device_key", fake_device_key)
    model = ThreadedReplicas(net, devices=2, serial=True)
    ad = TrainingAdapter(model, GWCNET_LAYOUT, module, "disparity_regression", "function", loss="smoothl1", estimator="dme")
    with torch.no_grad():
        out = model(left, right)[-1]
        assert [recs[0].shape[0] for _, recs in ad.capture.replicas()] == [2, 1]
        got = ad.estimate(out)
    torch.testing.assert_close(out, ref_out)
    torch.testing.assert_close(got, ref)
    assert ad.capture.count() == 0
    ad.remove()


def test_real_dataparallel_without_gpus_and_a_network_of_another_module(tmp_path: Path) -> None:
    """``nn.DataParallel`` on a machine without GPUs calls the module itself: one replica. The
    adapter looks through the wrapper, and refuses a network whose forward never calls the
    captured regression (PSMNet's ``basic`` next to ``models.stackhourglass``)."""
    if torch.cuda.is_available():
        pytest.skip("checks the CPU fallback of nn.DataParallel")
    net, module = load(tmp_path, "gwcnet")
    ref, _ = _step(net, net, module, GWCNET_LAYOUT, loss="midas")
    got, _ = _step(nn.DataParallel(net), net, module, GWCNET_LAYOUT, loss="midas")
    assert got == ref
    other, _ = load(tmp_path / "other", "pcwnet")
    with pytest.raises(ValueError, match=r"captures models\.gwcnet\.disparity_regression, but the network is models\.pwcnet\.PWCNet"):
        TrainingAdapter(nn.DataParallel(other), GWCNET_LAYOUT, module, "disparity_regression", "function")


@pytest.mark.cuda
@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two CUDA devices")
def test_dataparallel_on_gpus_keeps_the_volumes_on_their_devices(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Real DataParallel on two GPUs: every replica's CE runs on its GPU with its rows of the
    target, the loss equals the one-GPU loss, and what the loss adds on GPU 0 stays below what
    gathering the volumes there costs."""
    net, module = load(tmp_path, "gwcnet", maxdisp=48)
    net.cuda().train()
    g = torch.Generator().manual_seed(0)
    left, right = (torch.randn(4, 3, 64, 96, generator=g).cuda() for _ in range(2))
    disp = (torch.rand(4, 64, 96, generator=g) * 40 + 1).cuda()
    params = torch.stack((torch.ones(4, 64, 96), disp.cpu(), torch.ones(4, 64, 96)), 1)[:, None]

    def run(model: nn.Module, gather: bool) -> tuple[float, int]:
        ad = TrainingAdapter(model, GWCNET_LAYOUT, module, "disparity_regression", "function")
        outs = model(left, right)
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats(0)
        before = torch.cuda.memory_allocated(0)
        if gather:
            from midas_loss.adapters import adapter_loss

            loss = adapter_loss(GWCNET_LAYOUT, ad.capture.volumes(), outs, disp, None, params.cuda())
        else:
            loss = ad.loss(outs, disp, None, params)
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated(0) - before  # what the loss's forward adds on GPU 0
        loss.backward()
        ad.remove()
        return float(loss.detach()), peak

    devices: list[torch.device] = []
    real = loss_mod.volume_loss

    def spy(lay: object, vols: list[torch.Tensor], d: torch.Tensor, m: torch.Tensor, t: torch.Tensor | None, **kw: object) -> torch.Tensor:
        assert d.device == m.device == vols[0].device and (t is None or t.device == vols[0].device)
        devices.append(vols[0].device)
        return real(lay, vols, d, m, t, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(loss_mod, "volume_loss", spy)
    one, _ = run(net, gather=False)
    dp = nn.DataParallel(net, device_ids=[0, 1])
    gathered, gathered_peak = run(dp, gather=True)
    split, split_peak = run(dp, gather=False)
    assert devices == [torch.device("cuda", 0), torch.device("cuda", 1)]
    assert abs(split - one) <= 1e-5 * abs(one) and abs(gathered - one) <= 1e-5 * abs(one)
    assert split_peak < gathered_peak
