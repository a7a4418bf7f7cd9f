"""cluster_modes against scikit-learn's DBSCAN, pixel by pixel, on both backends (the torch
code and, when numba is installed, the compiled kernel), and the backends against each other."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from _backends import BACKENDS, needs_numba
from _reference import cluster_reference
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss import cluster_modes

RNG = np.random.default_rng(7)


def random_modes(b: int, n: int, h: int, w: int, d: int, *, grid: float | None = 0.5) -> np.ndarray:
    m = np.zeros((b, n, 3, h, w))
    m[:, :, 0] = RNG.uniform(0, 1, (b, n, h, w)) * (RNG.uniform(size=(b, n, h, w)) > 0.3)
    mu = RNG.uniform(0, d, (b, n, h, w))
    m[:, :, 1] = np.round(mu / grid) * grid if grid else mu  # a grid makes ties and exact gaps
    m[:, :, 2] = RNG.uniform(0.2, 3, (b, n, h, w))
    return m


def compare(m: np.ndarray, disp: np.ndarray, d: int, backend: str = "torch", **kw) -> None:
    got = cluster_modes(torch.from_numpy(m), torch.from_numpy(disp), d, backend=backend, **kw).double().numpy()
    b_, n, _, h, w = m.shape
    ref_kw = {k: v for k, v in kw.items() if k != "max_clusters"}
    for b in range(b_):
        for y in range(h):
            for x in range(w):
                ref = cluster_reference([tuple(m[b, k, :, y, x]) for k in range(n)], disp[b, y, x], d, **ref_kw)
                if kw.get("max_clusters"):
                    ref = ref[: kw["max_clusters"]]
                g = got[b, :, :, y, x]
                assert g.shape[0] >= len(ref)
                if ref:
                    np.testing.assert_allclose(g[: len(ref)], np.array(ref), atol=1e-9, err_msg=f"pixel {b, y, x}")
                assert (g[len(ref) :, 0] == 0).all() and (g[len(ref) :, 2] == 1).all()


@pytest.mark.parametrize("min_pts", [1, 2, 3, 5])
@pytest.mark.parametrize("drop_noise", [True, False])
@pytest.mark.parametrize("grid", [0.5, None])
@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_sklearn(min_pts: int, drop_noise: bool, grid: float | None, backend: str) -> None:
    d = 48
    m = random_modes(2, 12, 4, 5, d, grid=grid)
    disp = RNG.uniform(-2, d + 2, (2, 4, 5))
    disp[0, 0, 0] = np.nan
    disp[1, 0, 0] = np.inf
    compare(m, disp, d, backend, min_pts=min_pts, drop_noise=drop_noise)


@pytest.mark.parametrize("radius", [0.25, 1.0, 3.0, 10.0])
@pytest.mark.parametrize("backend", BACKENDS)
def test_radius(radius: float, backend: str) -> None:
    m = random_modes(1, 20, 3, 3, 96)
    compare(m, RNG.uniform(0, 96, (1, 3, 3)), 96, backend, radius=radius)


@pytest.mark.parametrize("backend", BACKENDS)
def test_label_parameters(backend: str) -> None:
    m = random_modes(1, 9, 3, 3, 64)
    compare(m, RNG.uniform(0, 64, (1, 3, 3)), 64, backend, label_weight=2.5, label_scale=1.7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_max_clusters_keeps_label_and_heaviest(backend: str) -> None:
    m = random_modes(1, 30, 4, 4, 192, grid=None)
    disp = RNG.uniform(0, 192, (1, 4, 4))
    compare(m, disp, 192, backend, max_clusters=2, drop_noise=False)
    out = cluster_modes(torch.from_numpy(m), torch.from_numpy(disp), 192, max_clusters=2, backend=backend)
    assert out.shape[1] == 2
    torch.testing.assert_close(out[:, 0, 1], torch.from_numpy(disp))


@pytest.mark.parametrize("right_first", [True, False])
@pytest.mark.parametrize("backend", BACKENDS)
def test_border_point_goes_to_first_seeded_cluster(right_first: bool, backend: str) -> None:
    # min_pts = 4: clusters {0, 0, 0, 0.5} and {6.5, 7, 7, 7}; 3.5 has 3 neighbours (a border
    # point) and reaches one core of each. scikit-learn gives it to the cluster seeded first.
    left = [(0.5, 0.0, 1.0)] * 3 + [(0.5, 0.5, 1.0)]
    right = [(0.4, 6.5, 2.0)] + [(0.4, 7.0, 2.0)] * 3
    pts = (right + left if right_first else left + right) + [(0.9, 3.5, 0.3)]
    m = np.array(pts, dtype=np.float64)[None, :, :, None, None]
    disp = np.array([[[30.0]]])
    compare(m, disp, 48, backend, min_pts=4)
    out = cluster_modes(torch.from_numpy(m), torch.from_numpy(disp), 48, min_pts=4, backend=backend)[0, :, :, 0, 0]
    joined = out[1]  # the cluster that took the border point is the heavier one either way
    assert joined[0] == pytest.approx((0.4 * 4 + 0.9) / 5 if right_first else (0.5 * 4 + 0.9) / 5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_label_alone_and_noise_dropped(backend: str) -> None:
    m = np.zeros((1, 3, 3, 1, 1))
    m[0, :, :, 0, 0] = [[0.6, 10.0, 1.0], [0.3, 11.0, 2.0], [0.1, 30.0, 0.5]]
    out = cluster_modes(torch.from_numpy(m), torch.tensor([[[40.0]]], dtype=torch.float64), 48, backend=backend)
    # the label stands alone at 40; (10, 11) form a cluster; 30 is noise.
    np.testing.assert_allclose(out[0, :, :, 0, 0].numpy(), [[1.0, 40.0, 0.8], [0.45, 10.5, 1.5]])


@pytest.mark.parametrize("backend", BACKENDS)
def test_invalid_labels_give_empty_pixels(backend: str) -> None:
    m = random_modes(1, 6, 1, 4, 32)
    disp = torch.tensor([[[float("nan"), -1.0, 32.0, float("inf")]]], dtype=torch.float64)
    out = cluster_modes(torch.from_numpy(m), disp, 32, backend=backend)
    assert (out[:, :, 0] == 0).all() and (out[:, :, 2] == 1).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_sequence_input_equals_concatenation(backend: str) -> None:
    a, b = random_modes(1, 4, 2, 2, 32), random_modes(1, 5, 2, 2, 32)
    disp = torch.full((1, 2, 2), 12.0, dtype=torch.float64)
    one = cluster_modes(torch.from_numpy(np.concatenate([a, b], 1)), disp, 32, backend=backend)
    two = cluster_modes([torch.from_numpy(a), torch.from_numpy(b)], disp, 32, backend=backend)
    torch.testing.assert_close(one, two)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float32_and_half_inputs(backend: str) -> None:
    m = torch.from_numpy(random_modes(1, 8, 3, 3, 48))
    disp = torch.full((1, 3, 3), 20.0)
    ref = cluster_modes(m, disp.double(), 48, backend=backend)
    got = cluster_modes(m.float(), disp, 48, backend=backend)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref.float(), atol=1e-5, rtol=0)
    half = cluster_modes(m.half(), disp.half(), 48)  # "auto": the torch code for half precision
    assert half.dtype == torch.float32 and torch.isfinite(half).all()
    torch.testing.assert_close(half, cluster_modes(m.half().float(), disp, 48, backend=backend))


@pytest.mark.parametrize("backend", BACKENDS)
@given(
    st.lists(st.tuples(st.floats(0.01, 1), st.integers(0, 40).map(float), st.floats(0.1, 3)), min_size=0, max_size=12),
    st.integers(0, 40).map(float),
    st.integers(1, 4),
)
@settings(max_examples=150, deadline=None)
def test_property_matches_sklearn_on_integer_grid(backend, points, label, min_pts) -> None:
    n = max(len(points), 1)
    m = np.zeros((1, n, 3, 1, 1))
    for i, p in enumerate(points):
        m[0, i, :, 0, 0] = p
    compare(m, np.array([[[label]]]), 48, backend, min_pts=min_pts)


class TestErrors:
    def test_params_shape(self) -> None:
        with pytest.raises(ValueError, match=r"modes: expected 3 channels \(w, mu, b\)"):
            cluster_modes(torch.zeros(1, 4, 2, 3, 3), torch.zeros(1, 3, 3), 8)

    def test_disp_shape(self) -> None:
        with pytest.raises(ValueError, match=r"disp: expected shape \(B, H, W\) = \(1, 3, 3\), got \(1, 3, 4\)"):
            cluster_modes(torch.zeros(1, 4, 3, 3, 3), torch.zeros(1, 3, 4), 8)

    def test_member_mismatch(self) -> None:
        with pytest.raises(ValueError, match=r"modes\[1\]: expected \(B, K, 3, H, W\) with B, H, W = 1, 3, 3"):
            cluster_modes([torch.zeros(1, 4, 3, 3, 3), torch.zeros(1, 4, 3, 3, 2)], torch.zeros(1, 3, 3), 8)

    def test_bad_backend(self) -> None:
        with pytest.raises(ValueError, match=re.escape("backend: expected one of 'auto', 'torch', 'numba', got 'cuda'")):
            cluster_modes(torch.zeros(1, 2, 3, 1, 1), torch.zeros(1, 1, 1), 8, backend="cuda")

    @needs_numba
    def test_numba_backend_rejects_half(self) -> None:
        with pytest.raises(ValueError, match=r'backend: "numba" takes float32/float64 CPU tensors, got torch.float16'):
            cluster_modes(torch.zeros(1, 2, 3, 1, 1, dtype=torch.float16), torch.zeros(1, 1, 1), 8, backend="numba")
        with pytest.raises(ValueError, match=r'backend: "numba" takes float32/float64 CPU tensors, got torch.bfloat16'):
            cluster_modes(torch.zeros(1, 2, 3, 1, 1), torch.zeros(1, 1, 1, dtype=torch.bfloat16), 8, backend="numba")

    def test_hyper_parameters(self) -> None:
        m, d = torch.zeros(1, 2, 3, 1, 1), torch.zeros(1, 1, 1)
        with pytest.raises(ValueError, match=re.escape("radius: expected a value >= 0.0, got -1")):
            cluster_modes(m, d, 8, radius=-1)
        with pytest.raises(ValueError, match=re.escape("min_pts: expected a value >= 1, got 0")):
            cluster_modes(m, d, 8, min_pts=0)
        with pytest.raises(ValueError, match=re.escape("label_scale: expected a value > 0.0, got 0")):
            cluster_modes(m, d, 8, label_scale=0)


def test_row_chunking_does_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    from midas_loss.kernels import chunks

    m = torch.from_numpy(random_modes(2, 10, 7, 5, 48))
    disp = torch.from_numpy(RNG.uniform(0, 48, (2, 7, 5)))
    whole = cluster_modes(m, disp, 48, backend="torch")
    monkeypatch.setattr(chunks, "CLUSTER_POINTS", 1)  # one row per chunk
    torch.testing.assert_close(cluster_modes(m, disp, 48, backend="torch"), whole)


def adversarial_modes(b: int, n: int, h: int, w: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Random modes on a half-integer grid (ties, gaps of exactly radius) with empty slots,
    invalid points and invalid labels, plus constructed pixels with border points between two
    clusters (both seed orders) and with ties in total weight."""
    m = random_modes(b, n, h, w, d)
    m[:, :, 0][RNG.uniform(size=(b, n, h, w)) < 0.1] = 0.0  # more empty slots, mu left in place
    bad = RNG.uniform(size=(b, n, h, w))
    m[:, :, 1][bad < 0.03] = np.nan  # w > 0 but mu not finite: invalid points
    m[:, :, 1][(bad >= 0.03) & (bad < 0.05)] = np.inf
    m[:, :, 0][(bad >= 0.05) & (bad < 0.06)] = np.nan
    disp = np.round(RNG.uniform(-2, d + 2, (b, h, w)) * 2) / 2
    disp[0, 0, 0], disp[0, 0, 1], disp[-1, -1, -1], disp[-1, 0, 0] = np.nan, -np.inf, float(d), -0.5
    # border points at 3.5 reached from {0, 0, 0, 0.5} and {6.5, 7, 7, 7} (min_pts 3 to 5)
    left = [(0.5, 0.0, 1.0)] * 3 + [(0.5, 0.5, 1.0)]
    right = [(0.4, 6.5, 2.0)] + [(0.4, 7.0, 2.0)] * 3
    for x, pts in enumerate([left + right, right + left]):
        pts = [*pts, (0.9, 3.5, 0.3), (0.2, 3.5, 0.7)]
        m[0, :, :, 1, x] = 0.0
        m[0, :, 2, 1, x] = 1.0
        m[0, : len(pts), :, 1, x] = np.array(pts)
        disp[0, 1, x] = 3.5 if x else 7.0
    # ties in total weight: weights on a grid in batch 1; at (0, 2, 0) two clusters whose total
    # weights differ in float64 but not once rounded to float32 (then the lower cluster first)
    m[-1, :, 0] = np.ceil(m[-1, :, 0] * 4) / 4
    m[0, :, :, 2, 0] = [0.0, 0.0, 1.0]
    m[0, :4, :, 2, 0] = [(0.5, 10.0, 1.0), (0.5, 10.5, 1.0), (0.5 + 1e-12, 30.0, 1.0), (0.5, 30.5, 1.0)]
    disp[0, 2, 0] = 20.0
    return m, disp


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("min_pts", [1, 2, 3, 5])
@pytest.mark.parametrize("drop_noise", [True, False])
@pytest.mark.parametrize("max_clusters", [None, 1, 4])
def test_backends_agree_exactly(dtype, min_pts: int, drop_noise: bool, max_clusters: int | None) -> None:
    # Same tests in the same dtype, same point order and same summation order: bit-identical.
    m, disp = adversarial_modes(2, 27, 5, 6, 40)
    kw = dict(radius=3.0, min_pts=min_pts, drop_noise=drop_noise, max_clusters=max_clusters)
    pts, label = torch.from_numpy(m).to(dtype), torch.from_numpy(disp).to(dtype)
    ref = cluster_modes(pts, label, 40, backend="torch", **kw)
    got = cluster_modes(pts, label, 40, backend="numba", **kw)
    assert got.dtype == ref.dtype == dtype and got.shape == ref.shape
    assert got.is_contiguous()
    torch.testing.assert_close(got, ref, rtol=0, atol=0, equal_nan=True)
    assert torch.isfinite(got).all()


@needs_numba
@pytest.mark.parametrize("radius", [0.1, 1.5, 7.0])
def test_backends_agree_on_float32_rounding_of_radius_and_labels(radius: float) -> None:
    # radius 0.1 is not a float32 number: both backends test gaps against float32(radius); a
    # float64 label is rounded to the float32 compute dtype first.
    m = random_modes(1, 30, 6, 6, 24, grid=0.1)
    disp = torch.from_numpy(RNG.uniform(0, 24, (1, 6, 6)))
    pts = torch.from_numpy(m).float()
    for min_pts in (2, 3):
        ref = cluster_modes(pts, disp, 24, radius=radius, min_pts=min_pts, backend="torch")
        got = cluster_modes(pts, disp, 24, radius=radius, min_pts=min_pts, backend="numba")
        torch.testing.assert_close(got, ref, rtol=0, atol=0)


@needs_numba
@pytest.mark.parametrize("first_slots", [1, 3, 64])
def test_numba_recluster_of_busy_pixels(monkeypatch: pytest.MonkeyPatch, first_slots: int) -> None:
    # Without max_clusters the first pass keeps FIRST_SLOTS slots; busier pixels are clustered
    # again with all K' slots, quieter outputs are cut to K'.
    m, disp = adversarial_modes(2, 20, 4, 5, 64)
    pts, label = torch.from_numpy(m), torch.from_numpy(disp)
    ref = cluster_modes(pts, label, 64, drop_noise=False, backend="torch")
    import midas_loss.kernels.cluster_numba as cluster_numba_mod  # needs numba

    monkeypatch.setattr(cluster_numba_mod, "FIRST_SLOTS", first_slots)
    got = cluster_modes(pts, label, 64, drop_noise=False, backend="numba")
    assert got.is_contiguous()
    torch.testing.assert_close(got, ref, rtol=0, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_valid_label_gives_no_slots(backend: str) -> None:
    m = torch.from_numpy(random_modes(2, 5, 3, 2, 16))
    out = cluster_modes(m, torch.full((2, 3, 2), float("nan"), dtype=torch.float64), 16, backend=backend)
    assert out.shape == (2, 0, 3, 3, 2)
    out = cluster_modes(m[:, :, :, :0], torch.zeros(2, 0, 2, dtype=torch.float64), 16, backend=backend)
    assert out.shape == (2, 0, 3, 0, 2)
    out = cluster_modes(m, torch.full((2, 3, 2), float("nan"), dtype=torch.float64), 16, max_clusters=2, backend=backend)
    assert out.shape == (2, 2, 3, 3, 2) and (out[:, :, 0] == 0).all() and (out[:, :, 2] == 1).all()


@needs_numba
def test_numba_backend_is_the_auto_choice_on_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    import midas_loss.kernels.cluster_numba as cluster_numba_mod  # needs numba

    calls = []
    real = cluster_numba_mod.cluster_numba
    monkeypatch.setattr(cluster_numba_mod, "cluster_numba", lambda *a, **k: calls.append(1) or real(*a, **k))
    m = torch.from_numpy(random_modes(1, 6, 2, 2, 16))
    disp = torch.full((1, 2, 2), 5.0, dtype=torch.float64)
    cluster_modes(m, disp, 16)
    cluster_modes(m.float(), disp, 16)
    assert len(calls) == 2
    cluster_modes(m.half(), disp, 16)  # half precision: the torch code
    cluster_modes(m, disp, 16, backend="torch")
    assert len(calls) == 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_radius_beyond_float32_range_is_one_neighbourhood(backend: str) -> None:
    # 1e39 overflows float32: it used to crash the torch code ("index -1 is out of bounds").
    m = torch.from_numpy(random_modes(1, 6, 2, 2, 32)).float()
    disp = torch.full((1, 2, 2), 5.0)
    out = cluster_modes(m, disp, 32, radius=1e39, backend=backend)
    ref = cluster_modes(m, disp, 32, radius=1e6, backend="torch")  # also spans every point
    assert torch.equal(out, ref) and out.shape[1] == 1
