"""ADL's compiled CPU kernel (``adl_target(..., backend="numba")``): against the per-pixel
reference written from the release's rules (tests/_adl_reference.py), against the vectorised
torch code (weights and scales bit for bit, means within a few ulp), and the backend choice and
its refusals. Small images only: the kernel's compile time counts in every fresh CI run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _adl_reference import ref_adl_dense
from _backends import needs_numba
from test_adl import labels

import midas_loss.kernels.runtime as runtime
from midas_loss import ADLTarget, adl_target, build_target, render_mixture

#: How far a cluster's mean may be from the torch code's, in units of the last place: the two
#: add the window's labels in different orders (midas_loss/kernels/adl_numba.py).
MEAN_ULPS = 4


def _compare_reference(disp: torch.Tensor, d: int, **kw: object) -> None:
    params = adl_target(disp, d, backend="numba", **kw)
    assert params.dtype == disp.dtype
    dense = render_mixture(params, d, normalize=False).double().numpy()
    ref, valid = ref_adl_dense(disp.numpy(), d, **kw)
    assert valid.any()
    err = np.abs(dense - ref).max(1)[valid]
    assert err.max() <= 1e-5, (float(err.max()), int((err > 1e-5).sum()))
    invalid = ~(torch.isfinite(disp) & (disp > 0) & (disp < d))
    assert (params[:, :, 0].sum(1)[invalid] == 0).all()  # no target where the label is invalid
    assert (params[:, :, 2][invalid.unsqueeze(1).expand(-1, params.shape[1], -1, -1)] == 1).all()


def _ulps(a: torch.Tensor, b: torch.Tensor) -> int:
    """The largest distance of two float tensors of one dtype in units of the last place."""
    ints = torch.int32 if a.dtype == torch.float32 else torch.int64
    ia, ib = a.contiguous().view(ints).to(torch.int64), b.contiguous().view(ints).to(torch.int64)
    same_sign = (a >= 0) == (b >= 0)
    assert bool(same_sign.all()), "means of opposite signs"
    return int((ia - ib).abs().max()) if a.numel() else 0


def _compare_torch(disp: torch.Tensor, d: int, **kw: object) -> None:
    fast = adl_target(disp, d, backend="numba", **kw)
    ref = adl_target(disp, d, backend="torch", **kw)
    assert fast.shape == ref.shape and fast.dtype == ref.dtype
    assert torch.equal(fast[:, :, 0], ref[:, :, 0])  # weights
    assert torch.equal(fast[:, :, 2], ref[:, :, 2])  # scales (and the empty slots' 1)
    assert _ulps(fast[:, :, 1], ref[:, :, 1]) <= MEAN_ULPS


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [48, 192, 256])
def test_matches_reference(d: int, dtype: torch.dtype) -> None:
    _compare_reference(labels(2, 5, 37, d, seed=d, dtype=dtype), d)


@needs_numba
@pytest.mark.parametrize("width", [5, 6, 9, 12])
def test_matches_reference_on_narrow_images(width: int) -> None:
    # W < window for 5 and 6: every pixel is near an edge, the reflected labels count twice
    _compare_reference(labels(2, 4, width, 48, seed=width), 48)


@needs_numba
@pytest.mark.parametrize(
    "kw",
    [
        {"window": 5, "radius": 2.0, "center_weight": 0.7},
        {"window": 1},
        {"window": 3, "scale": 1.5},
        {"top_k": 1},
        {"top_k": 2},
        {"top_k": 8},
    ],
)
def test_matches_reference_with_options(kw: dict[str, object]) -> None:
    _compare_reference(labels(1, 6, 30, 64, seed=5), 64, **kw)
    _compare_reference(labels(1, 3, 30, 64, seed=6, dtype=torch.float64), 64, **kw)


@needs_numba
def test_strict_bounds_and_the_last_bin() -> None:
    # labels exactly radius apart stay apart; labels in [D - 1, D) never cluster
    disp = torch.tensor([[[10.0, 13.0, 16.0, 10.0, 13.0, 7.0, 10.0, 10.0, 4.0, 1.0, 47.0, 46.9]]])
    _compare_reference(disp, 48)
    _compare_torch(disp, 48)
    _compare_reference(disp.double(), 48)


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [48, 192, 256])
def test_equals_the_torch_code(d: int, dtype: torch.dtype) -> None:
    for seed in range(3):
        _compare_torch(labels(2, 6, 41, d, seed=100 * seed + d, dtype=dtype), d)


@needs_numba
@pytest.mark.parametrize(
    "kw",
    [
        {"top_k": 1},
        {"top_k": 3},
        {"top_k": 8},
        {"top_k": 9},
        {"window": 5, "radius": 2.0, "center_weight": 0.7, "scale": 0.5},
        {"window": 15, "radius": 1.5},
        {"window": 21, "top_k": 4},
    ],
)
def test_equals_the_torch_code_with_options(kw: dict[str, object]) -> None:
    _compare_torch(labels(2, 4, 40, 64, seed=7), 64, **kw)
    _compare_torch(labels(1, 4, 40, 64, seed=8, dtype=torch.float64), 64, **kw)
    _compare_torch(labels(1, 3, 12, 64, seed=9), 64, **kw)  # narrow: W < 15, 21


@needs_numba
def test_quantized_labels_tie_at_the_top_k_cut_as_torch() -> None:
    # integer labels make equal cluster sizes, hence tied weights at the cut: the kernel takes
    # the torch code's choice among them (its topk)
    disp = labels(2, 5, 30, 48, seed=11).round()
    for k in (1, 2, 3):
        _compare_torch(disp, 48, top_k=k)


@needs_numba
def test_follows_the_label_and_leaves_it_alone() -> None:
    disp = labels(1, 3, 20, 48, seed=1)
    before = disp.clone()
    adl_target(disp, 48, backend="numba")
    assert torch.equal(disp.isnan(), before.isnan()) and torch.equal(disp.nan_to_num(), before.nan_to_num())
    # half-precision labels are computed in float32 on either backend
    for low in (disp.half(), disp.bfloat16()):
        out = adl_target(low, 48, backend="numba")
        assert out.dtype == torch.float32
        _compare_torch(low, 48)
    # a strided view (every other column) is read as it is
    wide = labels(2, 4, 40, 48, seed=2)
    _compare_torch(wide[:, :, ::2], 48)
    assert torch.equal(adl_target(wide[:, :, ::2], 48, backend="numba"), adl_target(wide[:, :, ::2].contiguous(), 48, backend="numba"))


@needs_numba
def test_threads_give_the_same_result() -> None:
    disp = labels(3, 7, 25, 48, seed=12)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = adl_target(disp, 48, backend="numba", top_k=3)
        torch.set_num_threads(2)
        two = adl_target(disp, 48, backend="numba", top_k=3)
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one, two)


@needs_numba
def test_auto_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    import midas_loss.kernels.adl_numba as kernel

    calls: list[torch.dtype] = []
    original = kernel.adl_target_numba

    def spy(disp: torch.Tensor, *args: object, **kw: object) -> torch.Tensor:
        calls.append(disp.dtype)
        return original(disp, *args, **kw)

    monkeypatch.setattr(kernel, "adl_target_numba", spy)
    disp = labels(1, 4, 16, 48, seed=3)
    adl_target(disp, 48)
    ADLTarget(48)(None, disp)
    build_target("adl", backend="auto")(None, disp, num_bins=48)
    adl_target(disp.half(), 48)
    assert calls == [torch.float32] * 4
    adl_target(disp, 48, backend="torch")
    ADLTarget(48, backend="torch")(None, disp)
    adl_target(disp.clone().requires_grad_(), 48)  # labels that need a gradient: the torch code
    assert len(calls) == 4
    # the device schedule keeps the torch code (its operation count: tests/test_adl.py)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    dev = adl_target(disp, 48)
    ADLTarget(48)(None, disp)
    assert len(calls) == 4
    monkeypatch.delenv("MIDAS_SCHEDULE")
    fast = adl_target(disp, 48)
    assert torch.equal(fast[:, :, 0], dev[:, :, 0]) and _ulps(fast[:, :, 1], dev[:, :, 1]) <= MEAN_ULPS


def test_backend_is_not_a_hyper_parameter() -> None:
    # caches record hparams: the backend must not make a cache of the same target differ
    assert ADLTarget(48, backend="torch").hparams == ADLTarget(48, backend="numba").hparams == ADLTarget(48).hparams
    assert "backend" not in ADLTarget(48, backend="torch").hparams
    assert repr(ADLTarget(48, backend="torch")) == repr(ADLTarget(48))


def test_refusals(monkeypatch: pytest.MonkeyPatch) -> None:
    disp = torch.rand(1, 4, 16) * 40
    with pytest.raises(ValueError, match="backend: expected one of 'auto', 'torch', 'numba', got 'fast'"):
        adl_target(disp, 48, backend="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="backend: expected one of"):
        ADLTarget(48, backend="cuda")  # type: ignore[arg-type]
    # not on the CPU (meta tensors stand in for an accelerator's)
    if runtime.HAVE_NUMBA:
        with pytest.raises(ValueError, match=r'backend: "numba" takes float32/float64 CPU tensors, got torch.float32 on meta'):
            adl_target(disp.to("meta"), 48, backend="numba")
    # the device schedule on the CPU
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    with pytest.raises(ValueError, match=r'backend: "numba" runs on the CPU schedule only, got MIDAS_SCHEDULE='):
        adl_target(disp, 48, backend="numba")
    monkeypatch.delenv("MIDAS_SCHEDULE")
    # numba missing
    monkeypatch.setattr(runtime, "HAVE_NUMBA", False)
    with pytest.raises(ValueError, match=r'backend: "numba" needs the numba package \(pip install "midas-loss\[fast\]"\)'):
        adl_target(disp, 48, backend="numba")
    with pytest.raises(ValueError, match='backend: "numba" needs the numba package'):
        ADLTarget(48, backend="numba")(None, disp)
    torch.testing.assert_close(adl_target(disp, 48), adl_target(disp, 48, backend="torch"), rtol=0, atol=0)
