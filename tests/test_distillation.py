"""DistillationTarget / distillation_target (the paper's Table 4 baselines) and DistributionCE:
properties of each method, written from their formulas, on CPU and under the device schedule."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss import (
    DISTILLATION_METHODS,
    DistillationTarget,
    DistributionCE,
    MixtureLaplacianCE,
    build_target,
    distillation_target,
    distribution_ce,
    loss_for_target,
    target_kind,
)
from midas_loss.kernels.launches import OpCounter

#: ATen operations (GPU launches) of one call with 3 and with 5 members, any image size.
OPS = {"kd": (3, 3), "average": (17, 25), "entropy": (48, 74), "confidence": (95, 121)}


def members(m: int, b: int, d: int, h: int, w: int, seed: int, dtype: torch.dtype = torch.float32) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.softmax(torch.randn(b, d, h, w, generator=g, dtype=torch.float64) * 3, 1).to(dtype) for _ in range(m)]


def entropy(p: torch.Tensor) -> torch.Tensor:
    return -(p * p.clamp_min(1e-300).log()).sum(1)


def ref_pixel(vols: list[np.ndarray], y: float, method: str, member: int, temperature: float, scale: float) -> np.ndarray:
    """One pixel's target from its members' distributions (D,), written from the formulas."""
    ps = [v / v.sum() for v in vols]
    m = len(ps)
    if method == "kd":
        return ps[member]
    if method == "average":
        a = np.full(m, 1.0 / m)
    elif method == "entropy":
        h = np.array([-(p * np.log(np.maximum(p, 1e-300))).sum() for p in ps])
        a = np.exp(-h / temperature - (-h / temperature).max())
        a /= a.sum()
    else:
        d = vols[0].shape[0]
        if not (np.isfinite(y) and 0 < y < d):
            a = np.full(m, 1.0 / m)
        else:
            t = np.exp(-np.abs(np.arange(d) - y) / scale)
            t /= t.sum()
            ce = np.array([-(t * np.log(np.maximum(p, np.finfo(np.float64).tiny))).sum() for p in ps])
            s = np.exp(ce - ce.max())
            s /= s.sum()
            a = np.ones(1) if m == 1 else (1 - s) / (m - 1)
    out = sum(ai * p for ai, p in zip(a, ps, strict=True))
    return out / out.sum()


@pytest.mark.parametrize("method", DISTILLATION_METHODS)
@pytest.mark.parametrize("m", [1, 2, 3])
def test_matches_the_formulas(method: str, m: int) -> None:
    vols = members(m, 2, 24, 3, 5, seed=m)
    disp = torch.rand(2, 3, 5, generator=torch.Generator().manual_seed(7)) * 26 - 1  # some invalid
    disp[0, 0, 0] = float("nan")
    out = distillation_target([v.double() for v in vols], disp.double(), method=method, member=m - 1)
    for b in range(2):
        for y in range(3):
            for x in range(5):
                ref = ref_pixel([v[b, :, y, x].double().numpy() for v in vols], float(disp[b, y, x]), method, m - 1, 1.0, 0.8)
                np.testing.assert_allclose(out[b, :, y, x].numpy(), ref, rtol=1e-10, atol=1e-13)


@settings(max_examples=25, deadline=None)
@given(
    method=st.sampled_from(DISTILLATION_METHODS),
    m=st.integers(1, 4),
    d=st.integers(2, 40),
    seed=st.integers(0, 10_000),
    dtype=st.sampled_from([torch.float32, torch.float64, torch.float16, torch.bfloat16]),
)
def test_properties(method: str, m: int, d: int, seed: int, dtype: torch.dtype) -> None:
    vols = members(m, 1, d, 2, 3, seed=seed, dtype=dtype)
    disp = torch.rand(1, 2, 3, generator=torch.Generator().manual_seed(seed)) * d
    out = distillation_target(vols, disp, method=method)
    assert out.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    assert (out >= 0).all()
    torch.testing.assert_close(out.sum(1), torch.ones_like(out.sum(1)), rtol=0, atol=1e-5)
    # identical members give that member, whatever the method
    same = distillation_target([vols[0]] * m, disp, method=method)
    p0 = vols[0].to(out.dtype)
    torch.testing.assert_close(same, p0 / p0.sum(1, keepdim=True), rtol=1e-5, atol=1e-6)
    if method == "average":
        mean = sum(v.to(out.dtype) / v.to(out.dtype).sum(1, keepdim=True) for v in vols) / m
        torch.testing.assert_close(out, mean / mean.sum(1, keepdim=True), rtol=1e-5, atol=1e-6)


def test_entropy_weighs_the_sure_member_more() -> None:
    d = 32
    sharp = torch.softmax(-(torch.arange(d, dtype=torch.float64) - 10).abs().view(1, d, 1, 1) / 0.5, 1)
    flat = torch.softmax(-(torch.arange(d, dtype=torch.float64) - 20).abs().view(1, d, 1, 1) / 6.0, 1)
    out = distillation_target([sharp, flat], method="entropy")
    a_sharp = (out - flat) / (sharp - flat)  # t = a p_sharp + (1 - a) p_flat, every bin
    a = float(a_sharp[0, 10, 0, 0])
    assert a > 0.5
    h = entropy(torch.cat([sharp, flat])).view(2)
    assert a == pytest.approx(float(torch.softmax(-h, 0)[0]), rel=1e-9)
    # a higher temperature evens the weights out
    hot = distillation_target([sharp, flat], method="entropy", temperature=100.0)
    assert 0.5 < float(((hot - flat) / (sharp - flat))[0, 10, 0, 0]) < a


def test_confidence_weighs_the_member_that_fits_the_label_more() -> None:
    d = 32
    near = torch.softmax(-(torch.arange(d, dtype=torch.float64) - 10).abs().view(1, d, 1, 1) / 1.0, 1)
    far = torch.softmax(-(torch.arange(d, dtype=torch.float64) - 20).abs().view(1, d, 1, 1) / 1.0, 1)
    disp = torch.full((1, 1, 1), 10.5, dtype=torch.float64)
    out = distillation_target([near, far], disp, method="confidence")
    a = float(((out - far) / (near - far))[0, 10, 0, 0])
    assert a > 0.99  # CA-MKD: 1 - softmax(CE) with CE(far) >> CE(near)
    moved = distillation_target([near, far], torch.full((1, 1, 1), 19.5, dtype=torch.float64), method="confidence")
    assert float(((moved - far) / (near - far))[0, 10, 0, 0]) < 0.01
    # without a valid label: the mean
    none = distillation_target([near, far], torch.full((1, 1, 1), float("nan"), dtype=torch.float64), method="confidence")
    torch.testing.assert_close(none, (near + far) / 2)


def test_kd_takes_the_chosen_member() -> None:
    vols = members(3, 1, 16, 2, 2, seed=1, dtype=torch.float64)
    for i in (0, 2, -1):
        out = distillation_target(vols, method="kd", member=i)
        torch.testing.assert_close(out, vols[i] / vols[i].sum(1, keepdim=True))


def test_module_family_and_loss() -> None:
    vols = members(3, 2, 16, 4, 6, seed=2)
    disp = torch.rand(2, 4, 6) * 15 + 0.5
    for method in DISTILLATION_METHODS:
        t = build_target(method)  # type: ignore[arg-type]
        assert isinstance(t, DistillationTarget) and target_kind(t) == "dense" and t.uses_members
        assert t.hparams["target"] == method
        torch.testing.assert_close(t(vols, disp), distillation_target(vols, disp, method=method))
        loss = loss_for_target(t, 16, weights=(0.5, 1.0))
        assert isinstance(loss, DistributionCE)
        logits = torch.randn(2, 16, 4, 6, requires_grad=True)
        value = loss([logits.log_softmax(1).exp(), torch.softmax(logits, 1)], t(vols, disp), disp)
        value.backward()
        assert torch.isfinite(value) and logits.grad.abs().sum() > 0


def test_distribution_ce_is_the_dense_mixture_ce() -> None:
    vols = members(2, 2, 16, 4, 6, seed=3)
    target = distillation_target(vols, method="average")
    pred = torch.softmax(torch.randn(2, 16, 4, 6), 1)
    disp = torch.rand(2, 4, 6) * 20 - 2  # some invalid
    mask = torch.rand(2, 4, 6) > 0.3
    for reduction in ("mean", "sum", "none"):
        torch.testing.assert_close(
            distribution_ce(pred, target, disp, mask, reduction=reduction),
            MixtureLaplacianCE(16, reduction=reduction)(pred, target, disp, mask),
        )
    torch.testing.assert_close(DistributionCE(16)(pred, target, disp), distribution_ce(pred, target, disp))
    valid = (disp > 0) & (disp < 16)
    expected = -(target * pred.log()).sum(1)[valid].mean()
    torch.testing.assert_close(distribution_ce(pred, target, disp), expected, rtol=1e-5, atol=1e-6)
    # fp16/bf16 predictions under autocast-like dtypes, logits, an empty mask
    for dt in (torch.float16, torch.bfloat16):
        v = distribution_ce(pred.to(dt), target, disp)
        assert v.dtype == torch.float32 and torch.isfinite(v)
    logits = torch.randn(2, 16, 4, 6, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda x: distribution_ce(x, target.double(), from_logits=True), (logits,))
    empty = distribution_ce(pred.requires_grad_(), target, disp, torch.zeros(2, 4, 6, dtype=torch.bool))
    assert float(empty.detach()) == 0.0
    empty.backward()


def test_refusals() -> None:
    vols = members(2, 1, 16, 2, 3, seed=4)
    with pytest.raises(ValueError, match="method"):
        distillation_target(vols, method="median")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="disp"):
        distillation_target(vols, method="confidence")
    with pytest.raises(ValueError, match="member"):
        distillation_target(vols, method="kd", member=2)
    with pytest.raises(ValueError, match="temperature"):
        distillation_target(vols, method="entropy", temperature=0.0)
    with pytest.raises(ValueError, match=r"member: expected only with method='kd'"):
        DistillationTarget("average", member=1)
    with pytest.raises(ValueError, match=r"finite|negative|member_probs"):
        distillation_target([vols[0], -vols[1]], method="average")
    with pytest.raises(ValueError, match=r"disp: expected shape"):
        distillation_target(vols, torch.ones(1, 3, 3), method="average")
    with pytest.raises(ValueError, match="dense"):
        distribution_ce(torch.rand(1, 16, 2, 3), torch.rand(1, 2, 3, 2, 3))
    with pytest.raises(ValueError, match="preset"):
        loss_for_target(DistillationTarget(), 16, preset="official")
    with pytest.raises(ValueError, match="normalize"):
        MixtureLaplacianCE(16, normalize=False)(torch.rand(1, 16, 2, 3), distillation_target(vols))


@pytest.mark.parametrize("method", DISTILLATION_METHODS)
def test_device_schedule_ops_do_not_grow_with_the_image(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    counts = {}
    for h, w in ((2, 3), (12, 20)):
        vols = members(3, 2, 24, h, w, seed=h)
        disp = torch.rand(2, h, w) * 24
        with OpCounter() as ops:
            distillation_target(vols, disp, method=method, check_values=False)
        counts[h] = ops.total
        assert ops.syncs == 0
    assert counts[2] == counts[12], counts
    vols, disp = members(5, 2, 24, 2, 3, seed=1), torch.rand(2, 2, 3) * 24
    with OpCounter() as five:
        distillation_target(vols, disp, method=method, check_values=False)
    # a + b M: what docs/baselines.md states
    assert (counts[2], five.total) == OPS[method], (counts[2], five.total)


@pytest.mark.parametrize("method", DISTILLATION_METHODS)
def test_device_schedule_gives_the_cpu_result(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    vols = members(3, 2, 24, 4, 5, seed=11)
    disp = torch.rand(2, 4, 5, generator=torch.Generator().manual_seed(1)) * 26 - 1
    cpu = distillation_target(vols, disp, method=method)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    dev = distillation_target(vols, disp, method=method)
    assert torch.equal(cpu, dev)
    torch.testing.assert_close(dev.sum(1), torch.ones(2, 4, 5), rtol=0, atol=1e-5)
