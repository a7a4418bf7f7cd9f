"""Head layouts, pairing and the adapter loss against per-pixel references."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from test_adapters_capture import load, pair

from midas_loss.adapters import (
    GWCNET_LAYOUT,
    LAYOUTS,
    PCWNET_LAYOUT,
    PSMNET_LAYOUT,
    AdapterLoss,
    HeadLayout,
    adapter_loss,
    capture_volumes,
    check_pairing,
    gwcnet,
    pair_volumes,
    pcwnet,
    psmnet,
)

D = 8


@pytest.mark.parametrize("name", ["psmnet", "gwcnet", "pcwnet"])
def test_layout_pairs_the_volumes_of_a_network_shaped_like_upstream(name: str, tmp_path: Path) -> None:
    """On a fake network with the upstream's call and return order, the layout's order gives
    each returned output the volume that regresses to it, its ``returned`` matches the number of
    outputs, and the residual outputs are exactly those with no volume."""
    layout = LAYOUTS[name]
    glue = {"psmnet": psmnet, "gwcnet": gwcnet, "pcwnet": pcwnet}[name]
    net, module = load(tmp_path, name)
    net.train()
    with glue.cpu_compat(module=module), glue.capture(net, module=module) as cap:
        outs = list(net(*pair()))
        recorded = cap.volumes()
    assert len(outs) == len(layout.returned) and len(recorded) == len(layout.regressed)
    paired = pair_volumes(layout, recorded)
    check_pairing(layout, paired, outs)
    ramp = torch.arange(D, dtype=torch.float32).view(1, D, 1, 1)
    estimates = [(v * ramp).sum(1) for v in recorded]
    for i, out in enumerate(outs):  # an output without a volume matches none of them
        hits = [e for e in estimates if torch.allclose(e, out.reshape(e.shape), atol=1e-4)]
        assert bool(hits) == (layout.returned[i] not in layout.residual)


def test_midas_weights_are_applied_per_paired_head() -> None:
    """The total is the weighted sum of the one-head losses of the paired volumes, so a wrong
    weight or order in a layout changes it."""
    from midas_loss.losses import mixture_laplacian_ce

    for layout in (PSMNET_LAYOUT, GWCNET_LAYOUT, PCWNET_LAYOUT):
        _, vols, outs, disp, mask, params = _case(layout)
        got = adapter_loss(layout, vols, outs, disp, mask, params, residual=False)
        paired = pair_volumes(layout, vols)
        ref = sum(
            w * mixture_laplacian_ce([v], params, disp, mask, weights=(1.0,))
            for w, v in zip(layout.volume_weights, paired, strict=True)
        )
        torch.testing.assert_close(got, ref)
        swapped = [*reversed(vols)]
        if len(set(layout.volume_weights)) > 1:
            assert not torch.allclose(adapter_loss(layout, swapped, outs, disp, mask, params, residual=False), got)


def test_layout_validation() -> None:
    with pytest.raises(ValueError, match="weights: expected 2 entries"):
        HeadLayout("x", ("a", "b"), ("a", "b"), (1.0,))
    with pytest.raises(ValueError, match="regressed: expected the returned outputs with a volume"):
        HeadLayout("x", ("a", "b"), ("a", "c"), (1.0, 1.0))


def test_upstream_masks() -> None:
    disp = torch.tensor([[[-1.0, 0.0, 5.0, 8.0, 9.0]]])
    assert PSMNET_LAYOUT.upstream_mask(disp, 8).tolist() == [[[True, True, True, False, False]]]
    assert GWCNET_LAYOUT.upstream_mask(disp, 8).tolist() == [[[False, False, True, False, False]]]


def test_pcwnet_pairing_on_the_fake_network(tmp_path: Path) -> None:
    from midas_loss.adapters import pcwnet

    net, module = load(tmp_path, "pcwnet")
    net.train()
    with pcwnet.cpu_compat(module=module), capture_volumes(net, module, "disparity_regression") as cap:
        outs = net(*pair())
        recorded = cap.volumes()
    paired = pair_volumes(PCWNET_LAYOUT, recorded)
    check_pairing(PCWNET_LAYOUT, paired, outs)  # each volume regresses to its returned output
    with pytest.raises(ValueError, match=r"output .combine.*head order is wrong"):
        check_pairing(PCWNET_LAYOUT, recorded, outs)  # call order taken as returned order
    with pytest.raises(ValueError, match="expected 5 volumes for pcwnet"):
        pair_volumes(PCWNET_LAYOUT, recorded[:4])


def _mixture(params: np.ndarray, d: int) -> np.ndarray:
    """Per-pixel reference of the discrete Laplacian mixture: sum_k w_k softmax_d(-|d-mu_k|/b_k)
    (each component normalised over d = 0..D-1), then divided by sum_k w_k."""
    k_, _, h, w = params.shape
    out = np.zeros((d, h, w))
    for y in range(h):
        for x in range(w):
            acc = np.zeros(d)
            tot = 0.0
            for k in range(k_):
                wk, mu, b = params[k, :, y, x]
                if wk <= 0:
                    continue
                lap = np.exp(-np.abs(np.arange(d) - mu) / b)
                acc += wk * lap / lap.sum()
                tot += wk
            out[:, y, x] = acc / tot if tot > 0 else 0
    return out


def _reference(layout, vols, outs, disp, mask, params, residual=True):
    """sum_h w_h mean_valid(-sum_d t log p) + sum_r w_r mean_mask(smooth_l1)."""
    b, d = vols[0].shape[:2]
    ordered = [vols[i] for i in layout.order]
    total = 0.0
    valid = mask & (disp > 0) & (disp < d) & (params[:, :, 0].max(1) > 0)
    for wt, v in zip(layout.volume_weights, ordered, strict=True):
        s, n = 0.0, 0
        for i in range(b):
            t = _mixture(params[i], d)
            for y in range(disp.shape[1]):
                for x in range(disp.shape[2]):
                    if valid[i, y, x]:
                        p = np.maximum(v[i, :, y, x], np.finfo(np.float32).tiny)
                        s += -(t[:, y, x] * np.log(p)).sum()
                        n += 1
        total += wt * s / max(n, 1)
    if residual:
        by_name = dict(zip(layout.returned, outs, strict=True))
        for name, wt in zip(layout.residual, layout.residual_weights, strict=True):
            e = by_name[name][mask] - disp[mask]
            a = np.abs(e)
            total += wt * np.where(a < 1, 0.5 * e * e, a - 0.5).mean()
    return total


def _case(layout: HeadLayout, seed: int = 0, dtype: torch.dtype = torch.float64, size=(2, 3, 4)):
    g = torch.Generator().manual_seed(seed)
    b, h, w = size
    n = len(layout.regressed)
    logits = [torch.randn(b, D, h, w, generator=g, dtype=dtype) for _ in range(n)]
    vols = [torch.softmax(z, 1) for z in logits]
    ramp = torch.arange(D, dtype=dtype).view(1, D, 1, 1)
    by_name = {name: (v * ramp).sum(1) for name, v in zip(layout.regressed, vols, strict=True)}
    outs = [by_name.get(name, torch.rand(b, h, w, generator=g, dtype=dtype) * D) for name in layout.returned]
    disp = torch.rand(b, h, w, generator=g, dtype=dtype) * (D + 2) - 1
    mask = layout.upstream_mask(disp, D)
    params = torch.zeros(b, 2, 3, h, w, dtype=dtype)
    params[:, 0, 0] = 0.7
    params[:, 0, 1] = disp.clamp(0, D - 1)
    params[:, 0, 2] = 0.9
    params[:, 1, 0] = 0.3
    params[:, 1, 1] = torch.rand(b, h, w, generator=g, dtype=dtype) * (D - 1)
    params[:, 1, 2] = 1.5
    params[0, :, 0, 0, 0] = 0  # a pixel without target
    return logits, vols, outs, disp, mask, params


@pytest.mark.parametrize("layout", [PSMNET_LAYOUT, GWCNET_LAYOUT, PCWNET_LAYOUT], ids=lambda lay: lay.name)
def test_midas_loss_matches_reference(layout: HeadLayout) -> None:
    _, vols, outs, disp, mask, params = _case(layout)
    got = adapter_loss(layout, vols, outs, disp, mask, params)
    ref = _reference(
        layout, [v.numpy() for v in vols], [o.numpy() for o in outs], disp.numpy(), mask.numpy(),
        params.numpy(),
    )
    assert got.dtype == torch.float64
    assert math.isclose(float(got), ref, rel_tol=1e-9, abs_tol=1e-9)


def test_residual_can_be_dropped_and_is_upstream_smooth_l1() -> None:
    _, vols, outs, disp, mask, params = _case(PCWNET_LAYOUT)
    with_res = adapter_loss(PCWNET_LAYOUT, vols, outs, disp, mask, params)
    without = adapter_loss(PCWNET_LAYOUT, vols, outs, disp, mask, params, residual=False)
    upstream = torch.nn.functional.smooth_l1_loss(outs[-1][mask], disp[mask])
    torch.testing.assert_close(with_res - without, 1.3 * upstream)


def test_laplacian_and_logits() -> None:
    logits, vols, outs, disp, mask, params = _case(GWCNET_LAYOUT)
    lap = adapter_loss(GWCNET_LAYOUT, vols, outs, disp, mask, loss="laplacian", scale=0.8)
    one_mode = torch.stack((torch.ones_like(disp), disp.clamp(0, D - 1), torch.full_like(disp, 0.8)), 1)[:, None]
    ref = _reference(
        GWCNET_LAYOUT, [v.numpy() for v in vols], [o.numpy() for o in outs], disp.numpy(),
        mask.numpy(), one_mode.numpy(),
    )
    assert math.isclose(float(lap), ref, rel_tol=1e-9)
    from_logits = adapter_loss(GWCNET_LAYOUT, logits, outs, disp, mask, params, from_logits=True)
    probs = adapter_loss(GWCNET_LAYOUT, vols, outs, disp, mask, params)
    torch.testing.assert_close(from_logits, probs)


def test_gradcheck_through_the_volumes() -> None:
    logits, _, outs, disp, mask, params = _case(PCWNET_LAYOUT, seed=1, size=(1, 2, 3))

    def f(*zs: torch.Tensor) -> torch.Tensor:
        vols = [torch.softmax(z, 1) for z in zs]
        o = list(outs)
        o[-1] = o[-1] + zs[0].sum(1) * 0.01  # the residual output depends on the inputs too
        return adapter_loss(PCWNET_LAYOUT, vols, o, disp, mask, params)

    zs = [z.clone().requires_grad_(True) for z in logits]
    assert torch.autograd.gradcheck(f, zs, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_volumes(dtype: torch.dtype) -> None:
    logits, _, outs, disp, mask, params = _case(PSMNET_LAYOUT, dtype=torch.float32)
    half = [torch.softmax(z, 1).to(dtype) for z in logits]
    got = adapter_loss(PSMNET_LAYOUT, half, [o.to(dtype) for o in outs], disp, mask, params)
    ref = adapter_loss(PSMNET_LAYOUT, [h.float() for h in half], outs, disp, mask, params)
    assert got.dtype == torch.float32 and torch.isfinite(got)
    torch.testing.assert_close(got, ref, rtol=1e-3, atol=1e-3)


def test_empty_mask_gives_zero_with_zero_gradients() -> None:
    logits, _, outs, disp, _, params = _case(PCWNET_LAYOUT, dtype=torch.float32)
    zs = [z.clone().requires_grad_(True) for z in logits]
    o = [x.clone().requires_grad_(True) for x in outs]
    mask = torch.zeros_like(disp, dtype=torch.bool)
    loss = adapter_loss(PCWNET_LAYOUT, [torch.softmax(z, 1) for z in zs], o, disp, mask, params)
    assert float(loss.detach()) == 0.0  # upstream's smooth-L1 would give NaN here
    loss.backward()
    assert all(float(z.grad.abs().max()) == 0 for z in zs)
    assert float(o[-1].grad.abs().max()) == 0


def test_function_and_module_agree_and_errors(tmp_path: Path) -> None:
    net, module = load(tmp_path, "gwcnet")
    net.train()
    g = torch.Generator().manual_seed(3)
    disp = torch.rand(2, 6, 10, generator=g) * D
    params = torch.stack((torch.ones_like(disp), disp, torch.ones_like(disp)), 1)[:, None]
    cap = capture_volumes(net, module, "disparity_regression", logits=True)
    head = AdapterLoss(GWCNET_LAYOUT, cap, verify=True)
    outs = net(*pair())
    mod = head(outs, disp, None, params)
    fun = adapter_loss(GWCNET_LAYOUT, cap.volumes(), outs, disp, None, params)
    torch.testing.assert_close(mod, fun)
    logit_head = AdapterLoss(GWCNET_LAYOUT, cap, from_logits=True)
    torch.testing.assert_close(logit_head(outs, disp, None, params), fun)
    assert "layout=gwcnet" in repr(head)
    with pytest.raises(ValueError, match="target: loss='midas' needs"):
        adapter_loss(GWCNET_LAYOUT, cap.volumes(), outs, disp)
    with pytest.raises(ValueError, match="outputs: expected 4 outputs"):
        adapter_loss(GWCNET_LAYOUT, cap.volumes(), outs[:3], disp, None, params)
    with pytest.raises(TypeError, match="outputs: expected the sequence"):
        adapter_loss(GWCNET_LAYOUT, cap.volumes(), outs[0], disp, None, params)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="loss: expected one of"):
        adapter_loss(GWCNET_LAYOUT, cap.volumes(), outs, disp, None, params, loss="l1")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="layout: expected a HeadLayout"):
        AdapterLoss("gwcnet", cap)  # type: ignore[arg-type]
    cap.remove()


def test_a_training_step_on_the_fake_network_lowers_the_loss(tmp_path: Path) -> None:
    from midas_loss.adapters.training import TrainingAdapter

    net, module = load(tmp_path, "gwcnet")
    net.train()
    left, right = pair(b=1, h=6, w=12)
    disp = torch.full((1, 6, 12), 3.0)
    params = torch.stack((torch.ones_like(disp), disp, torch.ones_like(disp)), 1)[:, None]
    ad = TrainingAdapter(net, GWCNET_LAYOUT, module, "disparity_regression", "function", loss="midas")
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    losses = []
    for _ in range(5):
        opt.zero_grad()
        outs = net(left, right)
        loss = ad.loss(outs, disp, GWCNET_LAYOUT.upstream_mask(disp, D), params)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert ad.capture.count() == 0  # records dropped after the loss
    assert losses[-1] < losses[0]
    ad.remove()
