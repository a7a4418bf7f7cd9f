"""Tests of the disparity estimators (soft-argmin, argmax, DME) against plain references."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss.estimators import (
    DME,
    ArgmaxDisparity,
    SoftArgmin,
    argmax_disparity,
    dme,
    soft_argmin,
)

# --------------------------------------------------------------------------------------------
# Plain per-pixel reference of the DME rule (ADL, CVPR 2024), written from the rule's text.


def _ref_window(curve: np.ndarray) -> tuple[int, int]:
    """Main mode [l, r] of a 1-D curve around its first argmax, with the lopsided rule."""
    size = len(curve)
    a = int(np.argmax(curve))
    r = a
    while r + 1 < size and not curve[r + 1] > curve[r]:  # walk right until the curve rises
        r += 1
    left = a
    while left - 1 >= 0 and not curve[left - 1] > curve[left]:  # walk left until it rises
        left -= 1
    if abs(2 * a - left - r) >= 3:
        half = min(r - a, a - left)
        left, r = a - half, a + half
    return left, r


def ref_dme_pixel(p: np.ndarray) -> float:
    """DME of one pixel's distribution ``p`` (D,), float64, with 0 for a mode without mass."""
    size = len(p)
    blur = np.array(
        [sum(p[k] for k in range(j - 2, j + 3) if 0 <= k < size) / 5 for j in range(size)]
    )
    bins = np.arange(size, dtype=np.float64)
    l1, r1 = _ref_window(blur)
    first = (bins >= l1) & (bins <= r1)
    l2, r2 = _ref_window(np.where(first, 0.0, blur))
    second = (bins >= l2) & (bins <= r2) & ~first
    keep = first if p[first].sum() >= p[second].sum() else second
    mass = p[keep].sum()
    if mass == 0:
        return 0.0
    return float((p[keep] * bins[keep]).sum() / mass)


def ref_dme(prob: torch.Tensor) -> np.ndarray:
    x = prob.detach().double().cpu().numpy()
    b, _d, h, w = x.shape
    out = np.zeros((b, h, w))
    for i in range(b):
        for y in range(h):
            for z in range(w):
                out[i, y, z] = ref_dme_pixel(x[i, :, y, z])
    return out


# --------------------------------------------------------------------------------------------
# Volumes


def multimodal(b: int, d: int, h: int, w: int, *, seed: int, modes: int = 3, noise: float = 1e-3):
    """Random mixtures of discretised Laplacians (locations may fall just outside 0..D-1)."""
    g = torch.Generator().manual_seed(seed)
    bins = torch.arange(d, dtype=torch.float64).view(1, 1, d, 1, 1)
    mu = torch.rand(b, modes, 1, h, w, generator=g, dtype=torch.float64) * (d + 6) - 3
    scale = torch.rand(b, modes, 1, h, w, generator=g, dtype=torch.float64) * 4 + 0.3
    weight = torch.rand(b, modes, 1, h, w, generator=g, dtype=torch.float64)
    p = (weight * torch.exp(-(bins - mu).abs() / scale)).sum(1)
    p = p + noise * torch.rand(b, d, h, w, generator=g, dtype=torch.float64)
    return p / p.sum(1, keepdim=True)


def special_pixels(d: int) -> torch.Tensor:
    """(1, D, 1, N) hand-made pixels: edges, lopsided modes, ties, uniform, all-zero."""
    cols = []
    bins = torch.arange(d, dtype=torch.float64)

    def lap(mu: float, b: float) -> torch.Tensor:
        return torch.exp(-(bins - mu).abs() / b)

    cols.append(torch.zeros(d))  # all zero
    cols.append(torch.full((d,), 1.0 / d))  # uniform
    cols.append(lap(0, 1.0))  # mode at bin 0
    cols.append(lap(d - 1, 1.0))  # mode at bin D-1
    one_hot = torch.zeros(d)
    one_hot[d // 2] = 1
    cols.append(one_hot)
    if d >= 3:
        two = torch.zeros(d)
        two[0] = two[d - 1] = 0.5  # equal masses at both ends: a tie
        cols.append(two)
    if d >= 12:
        # Two equal modes with dyadic values (all sums exact, whatever their order): a tie.
        tie = torch.zeros(d)
        for centre in (d // 4, (3 * d) // 4):
            tie[centre - 2 : centre + 3] = torch.tensor([1.0, 2.0, 2.0, 2.0, 1.0]) / 16
        cols.append(tie)
        cols.append(lap(d / 4, 1.0) + 0.9 * lap(3 * d / 4, 3.0))  # second mode heavier
        # Lopsided: a sharp cliff on the left, a long decaying tail on the right.
        tail = torch.where(bins >= d / 3, torch.exp(-(bins - d / 3) / (d / 6)), torch.zeros(d))
        cols.append(tail)
        cols.append(tail.flip(0))
        plateau = torch.where((bins >= d / 3) & (bins < d / 3 + 6), 1.0, 0.0)
        cols.append(plateau + 0.01 * lap(3 * d / 4, 2.0))
        narrow = torch.zeros(d)
        narrow[5], narrow[7] = 0.25, 0.75  # a narrow two-bin mode: exact plateaus after the blur
        cols.append(narrow)
    vol = torch.stack([c.double() for c in cols], dim=1)  # (D, N)
    sums = vol.sum(0, keepdim=True)
    vol = torch.where(sums > 0, vol / sums.clamp_min(1e-300), vol)
    return vol.view(1, d, 1, -1)


# --------------------------------------------------------------------------------------------
# DME against the reference


@pytest.mark.parametrize("d", [1, 2, 5, 48, 192, 257])
def test_dme_matches_reference_multimodal(d: int) -> None:
    h, w = (3, 4) if d > 48 else (4, 6)
    prob = multimodal(2, d, h, w, seed=d)
    out = dme(prob)
    assert out.shape == (2, h, w) and out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), ref_dme(prob), rtol=0, atol=1e-9)


@pytest.mark.parametrize("d", [1, 2, 3, 5, 48, 192, 257])
def test_dme_matches_reference_special_pixels(d: int) -> None:
    prob = special_pixels(d)
    out = dme(prob)
    np.testing.assert_allclose(out.numpy(), ref_dme(prob), rtol=0, atol=1e-9)


def test_dme_hand_computed_cases() -> None:
    d = 48
    prob = special_pixels(d)[0, :, 0]  # (D, N)
    out = dme(prob.view(1, d, 1, -1))[0, 0]
    assert out[0] == 0  # all-zero pixel: 0, not NaN
    # Uniform: the blurred curve rises over bins 0..2, is flat, and falls at the end. Its first
    # argmax is bin 2, the mode [0, 47] is lopsided, so the first window is 2 ± 2 = [0, 4]; the
    # second (first argmax 5, lopsided again) is 5 ± 5 minus the first = [5, 10], heavier
    # (6 bins against 5): the estimate is 7.5, whatever D >= 11 (a quirk of the rule itself).
    assert out[1] == 7.5
    assert out[4] == d // 2  # one-hot
    assert out[5] == 0  # equal masses at both ends: the first mode (bin 0) wins the tie
    # Two equal modes: the first mode (around the first argmax, the left one) wins the tie.
    assert out[6] == d // 4
    assert out[7] == pytest.approx(3 * d / 4, abs=0.5)  # the wider second mode is heavier
    assert out[11] == 5 * 0.25 + 7 * 0.75


def test_dme_single_bin_and_zero_volume() -> None:
    prob = torch.rand(2, 1, 3, 3)
    assert torch.equal(dme(prob), torch.zeros(2, 3, 3))
    assert torch.equal(dme(torch.zeros(1, 7, 2, 2)), torch.zeros(1, 2, 2))


def test_dme_is_scale_invariant_and_mirror_symmetric() -> None:
    d = 40
    prob = multimodal(1, d, 5, 5, seed=3)
    out = dme(prob)
    # A power of two scales exactly, so the windows cannot change.
    assert torch.equal(dme(prob * 8), out)
    # Mirroring D mirrors the estimate (continuous random volumes have no ties).
    torch.testing.assert_close(dme(prob.flip(1)), (d - 1) - out, rtol=0, atol=1e-9)


def test_dme_stays_inside_its_window_despite_rounding() -> None:
    # Found by hypothesis in CI: a mode at bin 0 gave -1.8e-15 before the clamp.
    g = torch.Generator().manual_seed(85)
    prob = torch.rand(1, 22, 2, 3, generator=g, dtype=torch.float64)
    prob = prob * (torch.rand(prob.shape, generator=g, dtype=torch.float64) < 0.3)
    out = dme(prob)
    assert bool(((out >= 0) & (out <= 21)).all())
    np.testing.assert_allclose(out.numpy(), ref_dme(prob), rtol=0, atol=1e-9)
    # Many sparse volumes: never outside [0, D-1].
    for seed in range(300):
        g = torch.Generator().manual_seed(seed)
        for d in (2, 5, 22):
            p = torch.rand(1, d, 2, 3, generator=g, dtype=torch.float64)
            p = p * (torch.rand(p.shape, generator=g, dtype=torch.float64) < 0.3)
            out = dme(p)
            assert bool(((out >= 0) & (out <= d - 1)).all()), (seed, d)


@settings(max_examples=25, deadline=None)
@given(
    d=st.integers(min_value=1, max_value=40),
    seed=st.integers(min_value=0, max_value=2**31 - 1),
    sparse=st.booleans(),
)
def test_dme_property_matches_reference(d: int, seed: int, sparse: bool) -> None:
    g = torch.Generator().manual_seed(seed)
    prob = torch.rand(1, d, 2, 3, generator=g, dtype=torch.float64)
    if sparse:  # many exact zeros: plateaus and empty modes
        prob = prob * (torch.rand(prob.shape, generator=g, dtype=torch.float64) < 0.3)
    out = dme(prob)
    assert bool(((out >= 0) & (out <= d - 1)).all())
    np.testing.assert_allclose(out.numpy(), ref_dme(prob), rtol=0, atol=1e-9)


@pytest.mark.parametrize("budget", [1, 50, 200, 700])
def test_dme_chunking_does_not_change_results(monkeypatch, budget: int) -> None:
    from midas_loss.kernels import chunks

    prob = multimodal(3, 10, 5, 7, seed=9).requires_grad_(True)
    whole = dme(prob)
    (grad_whole,) = torch.autograd.grad(whole.square().sum(), prob)
    monkeypatch.setattr(chunks, "DME_CPU_ELEMENTS", budget)
    assert len(list(chunks.chunk_slices(3, 5, 10 * 7, budget))) > 1
    chunked = dme(prob)
    (grad_chunked,) = torch.autograd.grad(chunked.square().sum(), prob)
    # The windows are per pixel; only the rounding of the final sums (BLAS blocking) may move.
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-12)
    torch.testing.assert_close(grad_chunked, grad_whole, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("batch", "height", "per_row", "budget"),
    [(3, 5, 7, 1), (3, 5, 7, 30), (3, 5, 7, 40), (2, 9, 4, 1000), (1, 4, 10, 25)],
)
def test_chunks_cover_every_pixel_once(batch: int, height: int, per_row: int, budget: int) -> None:
    from midas_loss.kernels.chunks import chunk_slices

    hits = torch.zeros(batch, height, dtype=torch.int64)
    for bs, hs in chunk_slices(batch, height, per_row, budget):
        hits[bs, hs] += 1
    assert bool((hits == 1).all())


def test_dme_float32_windows_are_exact_on_nearly_flat_volumes() -> None:
    # A constant floor under narrow modes: long, nearly flat float32 stretches where a float32
    # blur's rounding decides rises and falls. The windows must still be the exact rule's (the
    # reference evaluates it in float64 on the same float32 values).
    prob = multimodal(1, 192, 16, 24, seed=11, noise=0.0)
    prob = (prob + 1e-4).float()
    prob = prob / prob.sum(1, keepdim=True)
    np.testing.assert_allclose(dme(prob).double().numpy(), ref_dme(prob), rtol=0, atol=2e-4)


def test_dme_large_d() -> None:
    prob = multimodal(1, 512, 2, 2, seed=5)
    np.testing.assert_allclose(dme(prob).numpy(), ref_dme(prob), rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------------
# soft-argmin and argmax


def test_soft_argmin_matches_reference() -> None:
    prob = multimodal(2, 33, 3, 4, seed=1)
    ref = (prob.numpy() * np.arange(33).reshape(1, 33, 1, 1)).sum(1)
    np.testing.assert_allclose(soft_argmin(prob).numpy(), ref, rtol=1e-12, atol=1e-12)
    # Not renormalised: the expectation of the volume as given.
    np.testing.assert_allclose(soft_argmin(prob * 2).numpy(), 2 * ref, rtol=1e-12, atol=1e-12)


def test_argmax_matches_reference_first_on_ties() -> None:
    prob = multimodal(2, 21, 3, 4, seed=2).float()
    ref = prob.numpy().argmax(1)
    out = argmax_disparity(prob)
    assert out.dtype == torch.float32
    np.testing.assert_array_equal(out.numpy(), ref)
    tie = torch.zeros(1, 6, 1, 1)
    tie[0, [2, 4], 0, 0] = 0.5
    assert argmax_disparity(tie).item() == 2


def test_gradients_float64() -> None:
    prob = multimodal(1, 12, 2, 2, seed=4).requires_grad_(True)
    assert torch.autograd.gradcheck(soft_argmin, (prob,))
    # The windows are piecewise constant: tiny perturbations of a random volume keep them.
    assert torch.autograd.gradcheck(dme, (prob,), eps=1e-7, atol=1e-6)
    assert argmax_disparity(prob).requires_grad is False


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("fn", [soft_argmin, dme, argmax_disparity])
def test_half_precision_computes_in_float32(fn, dtype: torch.dtype) -> None:
    prob = multimodal(1, 64, 3, 3, seed=6).to(dtype)
    out = fn(prob)
    assert out.dtype == dtype
    assert bool(torch.isfinite(out).all())
    ref32 = fn(prob.float())  # the same half values, estimated in float32
    torch.testing.assert_close(out, ref32.to(dtype), rtol=0, atol=0)
    wide = fn(prob, dtype=torch.float32)
    assert wide.dtype == torch.float32
    torch.testing.assert_close(wide, ref32, rtol=0, atol=0)


def test_bf16_keeps_resolution_with_dtype_argument() -> None:
    prob = torch.zeros(1, 300, 1, 1, dtype=torch.bfloat16)
    prob[0, 257] = 1
    assert argmax_disparity(prob, dtype=torch.float32).item() == 257
    assert dme(prob, dtype=torch.float32).item() == 257


@pytest.mark.parametrize(
    ("fn", "module"), [(soft_argmin, SoftArgmin), (argmax_disparity, ArgmaxDisparity), (dme, DME)]
)
def test_modules_agree_with_functions(fn, module) -> None:
    prob = multimodal(2, 30, 3, 5, seed=7).float()
    torch.testing.assert_close(module()(prob), fn(prob), rtol=0, atol=0)
    torch.testing.assert_close(
        module(dtype=torch.float64)(prob), fn(prob, dtype=torch.float64), rtol=0, atol=0
    )


@pytest.mark.parametrize("fn", [soft_argmin, dme, argmax_disparity])
def test_input_errors(fn) -> None:
    with pytest.raises(TypeError, match=r"prob: expected a torch.Tensor"):
        fn(np.zeros((1, 4, 2, 2)))
    with pytest.raises(TypeError, match=r"prob: expected a floating-point tensor.*int64"):
        fn(torch.zeros(1, 4, 2, 2, dtype=torch.int64))
    with pytest.raises(
        ValueError, match=r"prob: expected a 4-D tensor \(B, D, H, W\), got shape \(4, 2, 2\)"
    ):
        fn(torch.zeros(4, 2, 2))
    with pytest.raises(ValueError, match=r"prob: expected at least one disparity bin"):
        fn(torch.zeros(1, 0, 2, 2))
    with pytest.raises(
        ValueError, match=r"prob: expected non-negative probabilities, got minimum -1"
    ):
        fn(-torch.ones(1, 4, 2, 2))
    with pytest.raises(ValueError, match=r"prob: expected finite values, got 1 NaN/inf"):
        fn(torch.tensor([1.0, float("nan")]).view(1, 2, 1, 1))
    fn(-torch.ones(1, 4, 2, 2), check_values=False)  # the value check can be skipped
    with pytest.raises(
        TypeError, match=r"dtype: expected None or a floating torch.dtype, got torch.int32"
    ):
        fn(torch.zeros(1, 4, 2, 2), dtype=torch.int32)


def test_empty_batch_and_pixels() -> None:
    for fn in (soft_argmin, dme, argmax_disparity):
        assert fn(torch.zeros(0, 5, 2, 2)).shape == (0, 2, 2)
        assert fn(torch.zeros(2, 5, 0, 3)).shape == (2, 0, 3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_cuda_matches_cpu(dtype: torch.dtype) -> None:
    prob = multimodal(2, 192, 8, 8, seed=8).to(dtype)
    for fn in (soft_argmin, dme, argmax_disparity):
        out = fn(prob.cuda())
        assert out.device.type == "cuda" and out.dtype == dtype
        # Compared in float32: a float16 output's spacing (0.125 above 128) would hide nothing.
        wide = fn(prob.cuda(), dtype=torch.float32).cpu()
        torch.testing.assert_close(wide, fn(prob, dtype=torch.float32), rtol=0, atol=1e-3)


# --------------------------------------------------------------------------------------------
# Opt-in: the authors' estimator (xxxupeng/ADL), from a checkout named by MIDAS_ADL.


def _load_adl_estimator():
    root = os.environ.get("MIDAS_ADL")
    if not root:
        pytest.skip("set MIDAS_ADL to an xxxupeng/ADL checkout to compare with the authors' DME")
    candidates = [
        Path(root) / "disparity_estimators" / "disparity_estimator.py",
        Path(root)
        / "stereo_toolbox"
        / "disparity_estimators"
        / "dominant_modal_disparity_estimator.py",
        Path(root),
    ]
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        pytest.skip(f"MIDAS_ADL={root}: no disparity_estimators/disparity_estimator.py there")
    spec = importlib.util.spec_from_file_location("_midas_adl_estimator", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if hasattr(module, "dominant_modal_estimator"):
        return lambda x: module.dominant_modal_estimator(x.shape[1])(x)[:, 0]
    return lambda x: module.dominant_modal_disparity_estimator(x, x.shape[1])[:, 0]


@pytest.mark.parametrize("d", [2, 3, 5, 48, 192, 257])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_authors_estimator(d: int, dtype: torch.dtype) -> None:
    # Volumes without constant floors: on (nearly) flat float32 stretches the release's float32
    # blur lets rounding pick the windows, where ``dme`` keeps the exact rule (see its docs).
    authors = _load_adl_estimator()
    for seed, prob in enumerate(
        (
            multimodal(2, d, 8, 8, seed=d),
            multimodal(2, d, 8, 8, seed=d + 1, modes=5, noise=0.0),
            torch.softmax(
                torch.randn(
                    2, d, 8, 8, generator=torch.Generator().manual_seed(d), dtype=torch.float64
                )
                * 3,
                1,
            ),
        )
    ):
        x = prob.to(dtype)
        atol = 1e-9 if dtype == torch.float64 else 1e-4
        torch.testing.assert_close(dme(x), authors(x), rtol=0, atol=atol, msg=f"volume {seed}")
