"""find_modes (Algorithm 1) against a literal per-pixel numpy loop."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from _backends import BACKENDS, needs_numba
from _reference import algorithm1, find_modes_reference
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss import count_modes, find_modes
from midas_loss.kernels import chunks
from midas_loss.kernels.runtime import HAVE_NUMBA

RNG = np.random.default_rng(1234)


def random_volume(b: int, d: int, h: int, w: int, *, noise: float = 0.01, peaks: int = 3) -> np.ndarray:
    bins = np.arange(d)[None, :, None, None]
    vol = np.zeros((b, d, h, w))
    for _ in range(peaks):
        mu = RNG.uniform(-2, d + 2, (b, 1, h, w))
        scale = RNG.uniform(0.3, 8, (b, 1, h, w))
        amp = RNG.uniform(0.05, 1, (b, 1, h, w))
        vol += amp * np.exp(-np.abs(bins - mu) / scale)
    vol += RNG.uniform(0, noise, vol.shape)
    return vol / vol.sum(1, keepdims=True)


def assert_matches(vol: np.ndarray, *, atol: float, backend: str = "torch", **kw) -> None:
    ref = find_modes_reference(vol, **kw)
    got = find_modes(torch.from_numpy(vol), backend=backend, **kw).double().numpy()
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=atol)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("d", [1, 2, 5, 48, 192, 257, 400])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_random_volumes_match_loop(d: int, dtype, backend: str) -> None:
    vol = random_volume(2, d, 3, 3).astype(dtype)
    assert_matches(vol, atol=1e-9 if dtype == np.float64 else 2e-5 * max(d, 1), backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sigma", [0.0, 1e-3, 0.02])
@pytest.mark.parametrize("eps", [0.0, 1e-3, 0.05])
def test_thresholds_match_loop(eps: float, sigma: float, backend: str) -> None:
    vol = random_volume(1, 64, 4, 4, noise=0.02)
    assert_matches(vol, atol=1e-9, eps=eps, sigma=sigma, backend=backend)


ADVERSARIAL = {
    "plateau": [0, 0.3, 0.3, 0.1, 0.1, 0.2, 0.2, 0, 0.5, 0.5, 0.5],
    "ties_far_apart": [0.4, 0.1, 0.0, 0.1, 0.4, 0.0],
    "spike": [0, 0, 0, 1.0, 0, 0, 0],
    "edge_left": [0.9, 0.05, 0.03, 0.02, 0, 0],
    "edge_right": [0, 0, 0.02, 0.03, 0.05, 0.9],
    "both_edges": [0.5, 0.0, 0.0, 0.0, 0.5],
    "flat_below_eps": [0.0005] * 8,
    "all_zero": [0.0] * 6,
    "valley_shared": [0.1, 0.5, 0.2, 0.05, 0.3, 0.6, 0.2],
    "valley_tie": [0.1, 0.4, 0.1, 0.4, 0.1],
    "staircase": [0.1, 0.1005, 0.101, 0.1015, 0.2, 0.3],
    "sawtooth": [0.2, 0.05, 0.2, 0.05, 0.2, 0.05, 0.2],
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", sorted(ADVERSARIAL))
def test_adversarial_shapes(name: str, backend: str) -> None:
    p = np.array(ADVERSARIAL[name], dtype=np.float64)
    assert_matches(p.reshape(1, -1, 1, 1), atol=1e-12, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_wide_smooth_peak_is_cut_by_literal_sigma(backend: str) -> None:
    d = np.arange(192)
    p = np.exp(-(((d - 96) / 40.0) ** 2))
    p /= p.sum()
    cut = find_modes(torch.from_numpy(p).view(1, -1, 1, 1), backend=backend)
    whole = find_modes(torch.from_numpy(p).view(1, -1, 1, 1), sigma=0.0, backend=backend)
    assert cut.shape[1] > 1  # the flat top stops the walk at sigma = 1e-3
    assert whole.shape[1] == 1 and whole[0, 0, 0, 0, 0] == pytest.approx(1.0)
    assert_matches(p.reshape(1, -1, 1, 1), atol=1e-9, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_spike_has_zero_scale_and_known_values(backend: str) -> None:
    p = torch.zeros(1, 10, 1, 1, dtype=torch.float64)
    p[0, 4] = 0.7
    p[0, 8] = 0.3
    out = find_modes(p, backend=backend)[0, :, :, 0, 0]
    torch.testing.assert_close(out, torch.tensor([[0.7, 4.0, 0.0], [0.3, 8.0, 0.0]], dtype=torch.float64))


@pytest.mark.parametrize("backend", BACKENDS)
def test_max_modes_keeps_first_in_extraction_order(backend: str) -> None:
    vol = random_volume(1, 96, 5, 5, noise=0.03)
    full = find_modes(torch.from_numpy(vol), backend=backend)
    capped = find_modes(torch.from_numpy(vol), max_modes=3, backend=backend)
    assert capped.shape[1] == 3
    torch.testing.assert_close(capped, full[:, :3])
    wide = find_modes(torch.from_numpy(vol), max_modes=full.shape[1] + 4, backend=backend)
    torch.testing.assert_close(wide[:, : full.shape[1]], full)
    assert (wide[:, full.shape[1] :, 0] == 0).all() and (wide[:, full.shape[1] :, 2] == 1).all()


def test_chunking_does_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    vol = torch.from_numpy(random_volume(2, 40, 7, 5))
    whole = find_modes(vol)
    monkeypatch.setattr(chunks, "MODES_ELEMENTS", 40 * 5)  # one row per chunk
    torch.testing.assert_close(find_modes(vol), whole)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("bins", [1, 2, 3, 48])  # the first and last bin have one neighbour
def test_count_modes_matches_loop(backend: str, bins: int) -> None:
    vol = random_volume(1, bins, 3, 4)
    counts = count_modes(torch.from_numpy(vol), backend=backend)
    for y in range(3):
        for x in range(4):
            assert counts[0, y, x] == len(algorithm1(vol[0, :, y, x]))


def test_float16_matches_loop_in_float16() -> None:
    vol = random_volume(1, 48, 4, 4).astype(np.float16)
    out = find_modes(torch.from_numpy(vol))
    assert out.dtype == torch.float32
    ref = find_modes_reference(vol)  # numpy loop in float16 arithmetic
    assert out.shape == ref.shape
    np.testing.assert_allclose(out.numpy(), ref, atol=2e-5 * 48)


def test_bfloat16_matches_loop_in_bfloat16() -> None:
    vol = torch.from_numpy(random_volume(1, 48, 4, 4)).to(torch.bfloat16)

    def sub(a: float, b: float) -> float:
        return float(torch.tensor(a, dtype=torch.bfloat16) - torch.tensor(b, dtype=torch.bfloat16))

    out = find_modes(vol)
    ref = find_modes_reference(vol.float().numpy(), sub=sub)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    np.testing.assert_allclose(out.numpy(), ref, atol=2e-5 * 48)


@pytest.mark.parametrize("backend", BACKENDS)
def test_output_follows_device_and_float_dtype(backend: str) -> None:
    vol = torch.from_numpy(random_volume(1, 16, 2, 2)).float()
    out = find_modes(vol, backend=backend)
    assert out.dtype == torch.float32 and out.device == vol.device


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    vol = torch.from_numpy(random_volume(2, 192, 8, 8)).float()
    torch.testing.assert_close(find_modes(vol.cuda()).cpu(), find_modes(vol), atol=1e-5, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_image(backend: str) -> None:
    out = find_modes(torch.zeros(1, 8, 0, 3), max_modes=2, backend=backend)
    assert find_modes(torch.zeros(2, 8, 3, 0), backend=backend).shape == (2, 0, 3, 3, 0)
    assert out.shape == (1, 2, 3, 0, 3)


@pytest.mark.parametrize("backend", BACKENDS)
@given(
    st.lists(st.sampled_from([0.0, 0.001, 0.002, 0.01, 0.05, 0.1, 0.3]), min_size=1, max_size=24),
    st.sampled_from([0.0, 1e-3, 0.01]),
)
@settings(max_examples=150, deadline=None)
def test_property_matches_loop_on_quantised_values(backend: str, values: list[float], sigma: float) -> None:
    # Few distinct values: many ties, plateaus and exactly-flat edges.
    p = np.array(values, dtype=np.float64).reshape(1, -1, 1, 1)
    assert_matches(p, atol=1e-10, sigma=sigma, backend=backend)  # float64 prefix-sum rounding


@pytest.mark.parametrize("backend", BACKENDS)
@given(st.lists(st.floats(0, 1), min_size=2, max_size=40))
@settings(max_examples=100, deadline=None)
def test_property_weights_partition_mass(backend: str, values: list[float]) -> None:
    p = torch.tensor(values, dtype=torch.float64).view(1, -1, 1, 1)
    out = find_modes(p, eps=0.0, sigma=0.0, backend=backend)
    # With eps = 0 every bin of positive mass is extracted exactly once.
    assert float(out[0, :, 0].sum()) == pytest.approx(float(p.sum()), abs=1e-12)
    assert (out[0, :, 2] >= 0).all()




@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("max_modes", [None, 1, 4, 12])
def test_backends_agree_bit_for_bit(dtype: torch.dtype, max_modes: int | None) -> None:
    g = torch.Generator().manual_seed(7)
    vol = torch.rand(2, 96, 9, 11, generator=g, dtype=dtype)
    vol = vol * (torch.rand(vol.shape, generator=g, dtype=dtype) < 0.6)  # exact zeros and flats
    vol = torch.cat([vol, (vol * 16).round() / 16], 0)  # many ties
    vol[0, :, 0, :3] = 0  # pixels without mass
    counts = count_modes(vol, backend="torch")
    assert int(counts.max()) > 32 and int(counts.min()) == 0  # the kernel's three sorts are used
    a = find_modes(vol, max_modes=max_modes, backend="torch")
    b = find_modes(vol, max_modes=max_modes, backend="numba")
    assert a.shape == b.shape and a.dtype == b.dtype
    # The kernel adds the prefix sums and evaluates the interval formulas in the torch code's
    # order: the same bits, not only the same modes.
    assert torch.equal(a, b)
    assert torch.equal(counts, count_modes(vol, backend="numba"))


@pytest.mark.parametrize("backend", BACKENDS)
def test_many_peaks_and_peaks_past_64_bins(backend: str) -> None:
    # A sawtooth with random (and tied) heights: ~D/2 peaks per pixel, more than 32 (the
    # kernel's counting-rank limit) and spread over several 64-bin words.
    rng = np.random.default_rng(5)
    d = 150
    vol = np.zeros((1, d, 2, 3))
    vol[:, ::2] = rng.choice([0.01, 0.02, 0.05, 0.1], size=(1, (d + 1) // 2, 2, 3))
    vol[:, 1::2] = 0.001 * rng.integers(0, 3, size=(1, d // 2, 2, 3))
    assert_matches(vol, atol=1e-10, backend=backend)
    assert_matches(vol, atol=1e-10, backend=backend, max_modes=40)


@needs_numba
def test_numba_takes_strided_views_and_auto_uses_it() -> None:
    vol = torch.from_numpy(random_volume(2, 64, 6, 10, noise=0.03))
    view = vol.permute(0, 1, 3, 2)[:, ::2]  # non-contiguous
    torch.testing.assert_close(
        find_modes(view, backend="numba"), find_modes(view.contiguous(), backend="torch"), rtol=0, atol=1e-9
    )
    assert torch.equal(find_modes(vol), find_modes(vol, backend="numba"))


class TestErrors:
    def test_rank(self) -> None:
        with pytest.raises(ValueError, match=r"prob: expected a 4-D tensor \(B, D, H, W\), got shape \(8, 2, 2\)"):
            find_modes(torch.rand(8, 2, 2))

    def test_dtype(self) -> None:
        with pytest.raises(TypeError, match=r"prob: expected a floating-point tensor.*got dtype torch\.int64"):
            find_modes(torch.ones(1, 4, 2, 2, dtype=torch.int64))

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
    def test_non_finite(self, bad: float, dtype: torch.dtype) -> None:
        p = torch.rand(1, 4, 2, 2).to(dtype)
        p[0, 1, 0, 0] = bad
        with pytest.raises(ValueError, match="prob: expected finite values, got 1 NaN/inf"):
            find_modes(p)

    def test_negative(self) -> None:
        p = torch.rand(1, 4, 2, 2)
        p[0, 1, 0, 0] = -0.5
        with pytest.raises(ValueError, match=re.escape("prob: expected non-negative probabilities, got minimum -0.5")):
            find_modes(p)

    def test_thresholds(self) -> None:
        with pytest.raises(ValueError, match=re.escape("sigma: expected a value >= 0.0, got -0.1")):
            find_modes(torch.rand(1, 4, 2, 2), sigma=-0.1)
        with pytest.raises(ValueError, match=re.escape("max_modes: expected a value >= 1, got 0")):
            find_modes(torch.rand(1, 4, 2, 2), max_modes=0)
        with pytest.raises(TypeError, match=re.escape("max_modes: expected an integer, got float 2.5")):
            find_modes(torch.rand(1, 4, 2, 2), max_modes=2.5)

    def test_backend(self) -> None:
        with pytest.raises(ValueError, match=re.escape("backend: expected one of 'auto', 'torch', 'numba', got 'fast'")):
            find_modes(torch.rand(1, 4, 2, 2), backend="fast")
        if HAVE_NUMBA:
            with pytest.raises(ValueError, match=r'backend: "numba" takes float32/float64 CPU tensors, got torch.float16'):
                find_modes(torch.rand(1, 4, 2, 2).half(), backend="numba")
            with pytest.raises(ValueError, match="backend:"):
                count_modes(torch.rand(1, 4, 2, 2).bfloat16(), backend="numba")

    def test_tensor_type(self) -> None:
        with pytest.raises(TypeError, match=re.escape("prob: expected a torch.Tensor, got ndarray")):
            find_modes(np.zeros((1, 4, 2, 2)))
