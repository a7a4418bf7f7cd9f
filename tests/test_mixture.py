"""render_mixture and the closed-form Laplacian normaliser against plain dense float64 references."""

from __future__ import annotations

import math

import pytest
import torch
from _dispatch import RecordSizes
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss.mixture import (
    MIN_SCALE,
    RenderMixture,
    exp_floor,
    laplacian_log_normalizer,
    mixture_weight,
    render_mixture,
)

CUDA = torch.cuda.is_available()


def brute_log_z(mu: float, b: float, d: int) -> float:
    """log sum_{k=0}^{D-1} exp(-|k - mu| / b), summed term by term (log-sum-exp in floats)."""
    b = max(b, MIN_SCALE)
    ex = [-abs(k - mu) / b for k in range(d)]
    top = max(ex)
    return top + math.log(sum(math.exp(e - top) for e in ex))


def dense_reference(params: torch.Tensor, d: int, min_scale: float = MIN_SCALE) -> torch.Tensor:
    """Per-mode softmax over the bins, weighted, summed and normalised; float64, built densely."""
    p = params.double()
    w, mu, b = p[:, :, 0:1], p[:, :, 1:2], p[:, :, 2:3]
    active = (w > 0) & torch.isfinite(w) & torch.isfinite(mu) & torch.isfinite(b)
    w = torch.where(active, w, 0.0)
    mu = torch.where(active, mu, 0.0)
    b = torch.where(active, b, 1.0).clamp_min(min_scale)
    bins = torch.arange(d, dtype=torch.float64).view(1, 1, d, 1, 1)
    lap = torch.softmax(-(bins - mu).abs() / b, dim=2) * w  # (B, K, D, H, W)
    mix = lap.sum(1)
    total = mix.sum(1, keepdim=True)
    return torch.where(total > 0, mix / total.clamp_min(1e-300), 0.0)


def random_params(b, k, h, w, d, *, seed=0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = torch.empty(b, k, 3, h, w, dtype=torch.float64)
    p[:, :, 0] = torch.rand(b, k, h, w, generator=g, dtype=torch.float64)
    p[:, :, 1] = (
        torch.rand(b, k, h, w, generator=g, dtype=torch.float64) * (d + 6) - 3
    )  # some outside
    p[:, :, 2] = torch.rand(b, k, h, w, generator=g, dtype=torch.float64) * 4 + 0.05
    # Empty slots (0, 0, 1), an all-empty pixel, a spike, a NaN placeholder, a negative weight.
    p[:, -1, 0] *= torch.rand(b, h, w, generator=g, dtype=torch.float64) > 0.5
    p[0, :, 0, 0, 0] = 0
    p[0, :, 1, 0, 0] = 0
    p[0, :, 2, 0, 0] = 1
    if h > 1:
        p[0, 0, 2, 1, 0] = 0.0  # spike (b = 0)
        p[0, 1, 0, 1, 0] = float("nan")
    if w > 1:
        p[0, 1, 0, 0, 1] = -0.5
        p[0, k - 1, 1, 0, 1] = float("nan")
    return p.to(dtype)


# ---------------------------------------------------------------------------------------------
# closed-form normaliser


@pytest.mark.parametrize("d", [1, 2, 48, 257])
@pytest.mark.parametrize("b", [1e-5, 1e-3, 0.05, 0.8, 3.0, 1e3, 1e7])
def test_log_normalizer_equals_brute_force(d, b):
    mus = [
        -40.0,
        -3.3,
        -0.5,
        0.0,
        0.25,
        1.0,
        d / 2 - 0.5,
        d / 2 + 0.37,
        d - 1.5,
        d - 1.0,
        d - 0.4,
        d + 0.0,
        d + 7.9,
    ]
    mu = torch.tensor(mus, dtype=torch.float64)
    got = laplacian_log_normalizer(mu, torch.full_like(mu, b), d)
    ref = torch.tensor([brute_log_z(m, b, d) for m in mus], dtype=torch.float64)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    mu32, b32 = mu.float(), torch.full_like(mu, b).float()
    got32 = laplacian_log_normalizer(mu32, b32, d)
    assert got32.dtype == torch.float32
    # against the exact value for the float32-rounded inputs
    ref32 = torch.tensor(
        [brute_log_z(float(m), float(b32[0]), d) for m in mu32], dtype=torch.float64
    )
    torch.testing.assert_close(got32.double(), ref32, rtol=2e-6, atol=2e-6)


def test_log_normalizer_numbers_broadcast_and_limits():
    # Python numbers, broadcasting, the min_scale keyword.
    assert laplacian_log_normalizer(3.0, 1.0, 10).shape == ()
    out = laplacian_log_normalizer(torch.tensor([[1.0], [2.5]]), torch.tensor([0.5, 1.0, 2.0]), 12)
    assert out.shape == (2, 3)
    assert math.isclose(
        float(laplacian_log_normalizer(5.0, 0.0, 10, min_scale=0.5)),
        brute_log_z(5.0, 0.5, 10),
        rel_tol=1e-6,
    )
    # Large b: Z -> D. Tiny b at an integer: Z -> 1; half-way between two bins: Z -> 2 exp(-0.5/b).
    assert math.isclose(float(laplacian_log_normalizer(10.0, 1e9, 64)), math.log(64), rel_tol=1e-6)
    assert abs(float(laplacian_log_normalizer(10.0, 1e-3, 64))) < 1e-6
    half = float(laplacian_log_normalizer(torch.tensor(10.5, dtype=torch.float64), 1e-3, 64))
    assert math.isclose(half, math.log(2) - 500.0, rel_tol=1e-12)
    # Far outside: -o/b + log Z(boundary), no overflow or underflow in log space.
    far = float(laplacian_log_normalizer(torch.tensor(-1e4, dtype=torch.float64), 1e-3, 64))
    assert math.isclose(far, -1e7 + brute_log_z(0.0, 1e-3, 64), rel_tol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    mu=st.floats(-50, 300, allow_nan=False),
    b=st.floats(1e-4, 1e4, allow_nan=False),
    d=st.integers(1, 260),
)
def test_log_normalizer_property(mu, b, d):
    got = float(
        laplacian_log_normalizer(
            torch.tensor(mu, dtype=torch.float64), torch.tensor(b, dtype=torch.float64), d
        )
    )
    assert math.isclose(got, brute_log_z(mu, b, d), rel_tol=1e-10, abs_tol=1e-10)


def test_log_normalizer_errors():
    with pytest.raises(ValueError, match=r"num_bins: expected a value >= 1, got 0"):
        laplacian_log_normalizer(1.0, 1.0, 0)
    with pytest.raises(TypeError, match=r"num_bins: expected an integer"):
        laplacian_log_normalizer(1.0, 1.0, 4.5)
    with pytest.raises(
        TypeError, match=r"mu: expected a floating-point tensor or number, got dtype torch.int64"
    ):
        laplacian_log_normalizer(torch.tensor([1, 2]), 1.0, 4)
    with pytest.raises(ValueError, match=r"min_scale: expected a value > 0.0, got 0.0"):
        laplacian_log_normalizer(1.0, 1.0, 4, min_scale=0.0)


# ---------------------------------------------------------------------------------------------
# render_mixture


@pytest.mark.parametrize("d", [1, 48, 257])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16])
def test_render_matches_dense_reference(d, dtype):
    params = random_params(2, 4, 5, 6, d, seed=d).to(dtype)
    out = render_mixture(params, d)
    assert out.shape == (2, d, 5, 6)
    assert out.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    ref = dense_reference(params, d)
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(out.double(), ref, rtol=tol, atol=tol)


@pytest.mark.parametrize("d", [1, 48, 257])
def test_render_invariants(d):
    params = random_params(2, 5, 7, 5, d, seed=1, dtype=torch.float32)
    out = render_mixture(params, d)
    weight = mixture_weight(params)
    has = weight > 0
    assert bool((out >= 0).all())
    sums = out.sum(1)
    torch.testing.assert_close(sums[has], torch.ones_like(sums[has]), rtol=0, atol=2e-6)
    assert bool((out.permute(0, 2, 3, 1)[~has] == 0).all())  # exact zeros without weight
    assert not bool(has[0, 0, 0])  # the all-empty pixel of random_params


def test_render_chunking_does_not_change_the_result():
    params = random_params(2, 3, 9, 4, 40, seed=2, dtype=torch.float32)
    ref = render_mixture(params, 40)
    for chunk in (1, 40 * 4 * 2 + 7, 10**9):
        torch.testing.assert_close(
            render_mixture(params, 40, chunk_elements=chunk), ref, rtol=0, atol=0
        )


def test_render_special_modes():
    d = 16
    p = torch.zeros(1, 2, 3, 1, 6, dtype=torch.float64)
    p[0, :, 2] = 1
    p[0, 0, 0] = 1
    p[0, 0, 1] = torch.tensor([5.0, 5.5, -7.0, 22.0, 3.0, 8.0], dtype=torch.float64)
    p[0, 0, 2] = torch.tensor([0.0, 0.0, 1.3, 0.7, 1e6, 1.0], dtype=torch.float64)
    # pixel 5: two equal spikes at 2 and 12
    p[0, :, 0, 0, 5] = 0.5
    p[0, :, 1, 0, 5] = torch.tensor([2.0, 12.0], dtype=torch.float64)
    p[0, :, 2, 0, 5] = 0.0
    out = render_mixture(p, d)[0, :, 0]
    # A spike at an integer is a delta; half-way it splits equally.
    assert out[5, 0] == 1 and out[:, 0].sum() == 1
    torch.testing.assert_close(out[5:7, 1], torch.tensor([0.5, 0.5], dtype=torch.float64))
    # Outside the range: the same as at the nearest boundary.
    at_zero = p.clone()
    at_zero[0, 0, 1, 0, 2] = 0.0
    at_top = p.clone()
    at_top[0, 0, 1, 0, 3] = d - 1.0
    torch.testing.assert_close(out[:, 2], render_mixture(at_zero, d)[0, :, 0, 2])
    torch.testing.assert_close(out[:, 3], render_mixture(at_top, d)[0, :, 0, 3])
    # Huge scale: uniform.
    torch.testing.assert_close(
        out[:, 4], torch.full((d,), 1.0 / d, dtype=torch.float64), rtol=1e-5, atol=0
    )
    assert out[2, 5] == 0.5 and out[12, 5] == 0.5


def test_render_never_builds_a_bkdhw_tensor():
    """The work space is a row block of (B, K, D, H, W), at most chunk_elements elements."""
    b, k, d, h, w = 2, 5, 64, 8, 6
    params = random_params(b, k, h, w, d, dtype=torch.float32)
    chunk = b * k * d * w * 3  # three rows of the (B, K, D, H, W) tensor
    with RecordSizes() as rec:
        out = render_mixture(params, d, chunk_elements=chunk)
    assert max(rec.sizes) <= max(chunk, b * d * h * w) < b * k * d * h * w
    torch.testing.assert_close(out, render_mixture(params, d))


def test_render_tails_use_the_exp_floor():
    # Far tails are floored at exp(exp_floor) (float32: ~1.8e-35), never subnormal.
    p = torch.tensor([1.0, 0.0, 0.01]).view(1, 1, 3, 1, 1)
    out = render_mixture(p, 32)[0, :, 0, 0]
    assert out[0] == 1
    assert torch.allclose(out[1:], torch.full((31,), math.exp(exp_floor(torch.float32))), rtol=1e-5)
    assert exp_floor(torch.float64) == -700.0


def test_render_module_and_weight():
    params = random_params(1, 3, 4, 4, 30, dtype=torch.float32)
    m = RenderMixture(30)
    torch.testing.assert_close(m(params), render_mixture(params, 30))
    assert "num_bins=30" in repr(m)
    torch.testing.assert_close(
        RenderMixture(30, min_scale=0.5)(params), render_mixture(params, 30, min_scale=0.5)
    )
    w = params[:, :, 0]
    active = (w > 0) & torch.isfinite(params).all(2)
    torch.testing.assert_close(mixture_weight(params), torch.where(active, w, 0.0).sum(1))


def test_render_gradient_free_and_empty_inputs():
    params = random_params(1, 2, 3, 3, 10, dtype=torch.float32).requires_grad_()
    assert not render_mixture(params, 10).requires_grad
    assert render_mixture(torch.zeros(2, 0, 3, 4, 5), 7).abs().sum() == 0  # K = 0
    assert render_mixture(torch.zeros(0, 2, 3, 4, 5), 7).shape == (0, 7, 4, 5)
    assert render_mixture(torch.zeros(1, 2, 3, 0, 5), 7).shape == (1, 7, 0, 5)


def test_render_errors():
    with pytest.raises(
        ValueError,
        match=r"params: expected a 5-D tensor \(B, K, 3, H, W\), got shape \(2, 3, 4, 5\)",
    ):
        render_mixture(torch.zeros(2, 3, 4, 5), 8)
    with pytest.raises(ValueError, match=r"params: expected 3 channels \(w, mu, b\) in dim 2"):
        render_mixture(torch.zeros(1, 2, 4, 3, 3), 8)
    with pytest.raises(TypeError, match=r"params: expected a floating-point tensor"):
        render_mixture(torch.zeros(1, 2, 3, 3, 3, dtype=torch.int64), 8)
    with pytest.raises(TypeError, match=r"params: expected a torch.Tensor, got list"):
        render_mixture([1.0], 8)
    with pytest.raises(ValueError, match=r"num_bins: expected a value >= 1, got 0"):
        render_mixture(torch.zeros(1, 1, 3, 1, 1), 0)
    with pytest.raises(ValueError, match=r"min_scale: expected a value > 0.0"):
        render_mixture(torch.zeros(1, 1, 3, 1, 1), 4, min_scale=-1.0)
    with pytest.raises(ValueError, match=r"chunk_elements: expected a value >= 1"):
        render_mixture(torch.zeros(1, 1, 3, 1, 1), 4, chunk_elements=0)


@pytest.mark.cuda
@pytest.mark.skipif(not CUDA, reason="needs CUDA")
def test_render_cuda_matches_cpu():
    params = random_params(2, 5, 16, 24, 192, dtype=torch.float32)
    torch.testing.assert_close(
        render_mixture(params.cuda(), 192).cpu(), render_mixture(params, 192), rtol=1e-5, atol=1e-6
    )
