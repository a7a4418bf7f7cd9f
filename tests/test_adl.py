"""ADLTarget / adl_target against the per-pixel reference written from the ADL release's rules
(tests/_adl_reference.py), and, opt-in, against the release itself (MIDAS_ADL = a checkout of
xxxupeng/ADL)."""

from __future__ import annotations

import os
import re
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from _adl_reference import ref_adl_dense

from midas_loss import (
    ADLTarget,
    MixtureLaplacianCE,
    adl_target,
    build_target,
    loss_for_target,
    mixture_laplacian_ce,
    render_mixture,
)
from midas_loss.kernels.launches import OpCounter


def labels(b: int, h: int, w: int, d: int, seed: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Piecewise labels with every case the rules single out: close and far neighbours, invalid
    (0, negative, NaN, inf, >= D), in [D - 1, D), tiny positive and at the image edges."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(b, h, 1, generator=g) * (d - 2) + 1
    steps = (torch.rand(b, h, w, generator=g) < 0.25) * (torch.rand(b, h, w, generator=g) - 0.5) * 12
    x = (base + steps.cumsum(2) + torch.randn(b, h, w, generator=g) * 0.7).clamp(-1, d + 4)
    pick = torch.rand(b, h, w, generator=g)
    x = torch.where(pick < 0.06, torch.zeros(()), x)
    x = torch.where((pick >= 0.06) & (pick < 0.08), torch.full((), float("nan")), x)
    x = torch.where((pick >= 0.08) & (pick < 0.10), d + torch.rand(b, h, w, generator=g) * 5, x)
    x = torch.where((pick >= 0.10) & (pick < 0.13), d - 1 + torch.rand(b, h, w, generator=g), x)
    x = torch.where((pick >= 0.13) & (pick < 0.14), torch.full((), 5e-7), x)
    x = torch.where((pick >= 0.14) & (pick < 0.15), torch.full((), float("inf")), x)
    return x.to(dtype)


def _compare(disp: torch.Tensor, d: int, **kw: object) -> None:
    params = adl_target(disp, d, **kw)
    dense = render_mixture(params, d, normalize=False).double().numpy()
    ref, valid = ref_adl_dense(disp.numpy(), d, **kw)
    assert valid.any()
    err = np.abs(dense - ref).max(1)[valid]
    assert err.max() <= 1e-5, (float(err.max()), int((err > 1e-5).sum()))
    # pixels without a valid label have no target at all
    assert (params[:, :, 0].sum(1)[~torch.from_numpy(valid)] == 0).all() or kw.get("top_k")


@pytest.mark.parametrize("d", [48, 192, 256])
def test_matches_reference(d: int) -> None:
    _compare(labels(2, 5, 37, d, seed=d), d)


@pytest.mark.parametrize("width", [5, 6, 9, 12])
def test_matches_reference_on_narrow_images(width: int) -> None:
    # every pixel is near an edge: the reflected labels count twice
    _compare(labels(2, 4, width, 48, seed=width), 48)


def test_matches_reference_in_float64_and_other_options() -> None:
    _compare(labels(1, 6, 30, 64, seed=3, dtype=torch.float64), 64)
    _compare(labels(1, 6, 30, 64, seed=4), 64, window=5, radius=2.0, center_weight=0.7)
    _compare(labels(1, 6, 30, 64, seed=5), 64, top_k=2)


def test_quantized_labels_hit_the_strict_bounds() -> None:
    # labels exactly radius apart: the strict bounds keep them apart
    disp = torch.tensor([[[10.0, 13.0, 16.0, 10.0, 13.0, 7.0, 10.0, 10.0, 4.0, 1.0, 47.0, 46.9]]])
    _compare(disp, 48)


def test_structure() -> None:
    disp = torch.tensor([[[10.0, 10.5, 11.0, 30.0, 30.5, 10.2, 10.1, 9.9, 10.0, 10.3]]])
    params = adl_target(disp, 48)
    assert params.shape == (1, 9, 3, 1, 10)
    w = params[:, :, 0]
    # pixel 4 (30.5): its cluster {30, 30.5} and the other 7 labels: 0.8 + 0.2 / 8, 0.2 * 7 / 8
    torch.testing.assert_close(w[0, :2, 0, 4], torch.tensor([0.825, 0.175]))
    assert params[0, 0, 1, 0, 4] == 30.5 and (params[0, :, 2, 0, 4][:2] == 0.8).all()
    torch.testing.assert_close(w.sum(1), torch.ones(1, 1, 10))
    # an isolated label: the release's target has mass 0.8 only
    lone = torch.zeros(1, 1, 12)
    lone[0, 0, 6] = 20.0
    p = adl_target(lone, 48)
    assert float(p[0, 0, 0, 0, 6]) == pytest.approx(0.8) and float(p[0, :, 0, 0, 6].sum()) == pytest.approx(0.8)
    assert float(render_mixture(p, 48, normalize=False)[0, :, 0, 6].sum()) == pytest.approx(0.8)
    assert float(render_mixture(p, 48)[0, :, 0, 6].sum()) == pytest.approx(1.0)
    assert (p[0, :, :, 0, 0] == torch.tensor([0.0, 0.0, 1.0])).all()  # invalid centre: empty slots


def test_does_not_modify_the_label_and_follows_dtype() -> None:
    disp = labels(1, 3, 20, 48, seed=1)
    before = disp.clone()
    adl_target(disp, 48)
    assert torch.equal(disp.isnan(), before.isnan()) and torch.equal(disp.nan_to_num(), before.nan_to_num())
    assert adl_target(disp.double(), 48).dtype == torch.float64
    assert adl_target(disp.half(), 48).dtype == torch.float32
    assert adl_target(disp.bfloat16(), 48).dtype == torch.float32


def test_module_family_and_loss() -> None:
    disp = labels(2, 4, 16, 32, seed=9)
    t = build_target("adl")
    assert isinstance(t, ADLTarget) and t.output_kind == "params" and not t.uses_members and not t.normalize
    vols = [torch.softmax(torch.randn(2, 32, 4, 16), 1)]
    torch.testing.assert_close(t(vols, disp), adl_target(disp, 32))
    torch.testing.assert_close(t(None, disp, num_bins=32), adl_target(disp, 32))
    torch.testing.assert_close(ADLTarget(32)(None, disp), adl_target(disp, 32))
    loss = loss_for_target(t, 32)
    assert isinstance(loss, MixtureLaplacianCE) and loss.normalize is False
    logits = torch.randn(2, 32, 4, 16, requires_grad=True)
    value = loss(torch.softmax(logits, 1), t(vols, disp), disp)
    value.backward()
    assert torch.isfinite(value) and logits.grad is not None and logits.grad.abs().sum() > 0
    # the release's loss: -sum(GT log p) / valid pixels, with GT of mass 0.8 where it is alone
    params = t(vols, disp)
    prob = torch.softmax(torch.randn(2, 32, 4, 16, dtype=torch.float64), 1)
    dense = render_mixture(params, 32, normalize=False).double()
    valid = (disp > 0) & (disp < 32)
    expected = -(dense * prob.log()).sum(1)[valid].sum() / valid.sum()
    got = mixture_laplacian_ce(prob, params, disp, normalize=False)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    assert t.hparams["target"] == "adl"


def test_refusals() -> None:
    disp = torch.rand(1, 4, 16) * 40
    with pytest.raises(ValueError, match="window"):
        adl_target(disp, 48, window=8)
    with pytest.raises(ValueError, match="top_k"):
        adl_target(disp, 48, top_k=10)
    with pytest.raises(ValueError, match="center_weight"):
        adl_target(disp, 48, center_weight=0.3)
    with pytest.raises(ValueError, match="num_bins"):
        adl_target(disp, 5)
    with pytest.raises(ValueError, match="width"):
        adl_target(torch.rand(1, 4, 4), 48)
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        adl_target(torch.rand(4, 16), 48)
    with pytest.raises(TypeError, match="disp"):
        adl_target(torch.ones(1, 4, 16, dtype=torch.long), 48)
    with pytest.raises(ValueError, match="num_bins"):
        ADLTarget()(None, disp)
    with pytest.raises(ValueError, match="one D"):
        ADLTarget(48)([torch.rand(1, 32, 4, 16)], disp)
    with pytest.raises(ValueError, match="normalize"):
        MixtureLaplacianCE(48, preset="official", normalize=False)
    with pytest.raises(ValueError, match="preset"):
        loss_for_target(ADLTarget(), 48, preset="official")


@pytest.mark.parametrize("size", [(4, 16), (24, 40)])
def test_device_schedule_ops_do_not_grow_with_the_image(size: tuple[int, int], monkeypatch: pytest.MonkeyPatch) -> None:
    h, w = size
    disp = labels(2, h, w, 48, seed=h)
    cpu = adl_target(disp, 48, backend="torch")  # the CPU schedule of the same code
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    with OpCounter() as ops:
        dev = adl_target(disp, 48)
    assert torch.equal(cpu, dev)
    assert ops.syncs == 0
    assert ops.total == 621, ops.total  # the count the module docstring states


# --------------------------------------------------------------------------------------------
# Opt-in: the ADL release itself (MIDAS_ADL = a checkout of xxxupeng/ADL).


def _release(num_bins: int) -> types.ModuleType:
    root = os.environ.get("MIDAS_ADL")
    if not root:
        pytest.skip("set MIDAS_ADL to an xxxupeng/ADL checkout to compare with its gt_distribution.py")
    path = Path(root) / "losses" / "gt_distribution.py"
    if not path.is_file():
        pytest.skip(f"MIDAS_ADL={root}: no losses/gt_distribution.py there")
    source = path.read_text()
    if num_bins != 192:
        # The release hard-codes 192 bins (its `disp >= 192` test and the cluster growth's
        # sentinel); at another D it is compared with that constant replaced by D.
        source = re.sub(r"\b192\b", str(num_bins), source)
    module = types.ModuleType(f"_adl_release_{num_bins}")
    exec(compile(source, str(path), "exec"), module.__dict__)
    return module


@pytest.mark.parametrize("d", [48, 192, 256])
def test_matches_the_release(d: int) -> None:
    release = _release(d)
    for seed, (h, w) in enumerate([(6, 40), (3, 9), (4, 5)]):
        disp = labels(2, h, w, d, seed=seed + d).nan_to_num(0.0, 0.0, 0.0)
        mask = (disp < d) & (disp > 0)
        disp_true = disp.clone()
        disp_true[~mask] = 0  # the release's training script, before its loss
        prob = torch.softmax(torch.randn(2, d, h, w, generator=torch.Generator().manual_seed(seed)), 1)
        loss = release.Adaptive_Multi_Modal_Cross_Entropy_Loss(prob, disp_true.clone(), mask, d)
        params = adl_target(disp, d)
        ours = mixture_laplacian_ce(prob, params, disp, normalize=False)
        torch.testing.assert_close(ours, loss, rtol=1e-5, atol=1e-5)
        gt = _release_dense(release, disp_true, mask, d)
        err = (render_mixture(params, d, normalize=False) - gt).abs().amax(1)[mask]
        assert float(err.max()) <= 1e-5, float(err.max())


def _release_dense(release: types.ModuleType, disp: torch.Tensor, mask: torch.Tensor, d: int) -> torch.Tensor:
    """The release's dense GT, read off its loss: at p = 1 everywhere, d loss / d p = -GT / N
    on the valid pixels (N of them)."""
    x = torch.ones(disp.shape[0], d, *disp.shape[1:], requires_grad=True)
    loss = release.Adaptive_Multi_Modal_Cross_Entropy_Loss(x, disp.clone(), mask, d)
    (grad,) = torch.autograd.grad(loss, x)
    return -grad * mask.sum()
