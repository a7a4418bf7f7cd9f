"""Tests of the official preset's fused compiled kernel (midas_loss.kernels.official_numba)
through :func:`midas_loss.official.official_target`.

The kernel must give exactly (atol=0) what the vectorized official code gives
(``backend="torch"``: official_find_modes per member, then official_cluster_modes), in float32
and float64, and agree with the per-pixel references of tests/_official_reference.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _backends import needs_numba
from _official_reference import ref_cluster, ref_split

import midas_loss.kernels.official_numba as official_numba
import midas_loss.official.clustering as official_clustering
from midas_loss.official import official_target

pytestmark = needs_numba

DTYPES = [torch.float32, torch.float64]


def multimodal(m: int, d: int, h: int, w: int, seed: int, *, peaks=3, noise=0.02, spread=0.3,
               dtype=torch.float32) -> torch.Tensor:
    """M member volumes (M, 1, D, H, W): shared random peaks moved by ``spread`` bins per
    member (so that chains collect many member slots), plus uniform noise."""
    g = torch.Generator().manual_seed(seed)
    bins = torch.arange(d, dtype=torch.float64).view(1, 1, d, 1, 1)
    mu = torch.rand(1, peaks, 1, h, w, generator=g, dtype=torch.float64) * (d - 1)
    mu = mu + torch.randn(m, peaks, 1, h, w, generator=g, dtype=torch.float64) * spread
    sc = torch.rand(1, peaks, 1, h, w, generator=g, dtype=torch.float64) * 4 + 0.3
    wt = torch.rand(m, peaks, 1, h, w, generator=g, dtype=torch.float64)
    p = torch.zeros(m, 1, d, h, w, dtype=torch.float64)
    for k in range(peaks):
        p += wt[:, k : k + 1] * torch.exp(-(bins - mu[:, k : k + 1]).abs() / sc[:, k : k + 1])
    p += torch.rand(m, 1, d, h, w, generator=g, dtype=torch.float64) * noise
    return (p / p.sum(2, keepdim=True)).to(dtype)


def labels(b: int, h: int, w: int, d: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    """Random labels in [0, D) with NaN, +-inf, 0, negative and >= D ones sprinkled in."""
    g = torch.Generator().manual_seed(seed)
    disp = torch.rand(b, h, w, generator=g, dtype=torch.float64) * (d - 1)
    flat = disp.view(-1)
    special = [float("nan"), float("inf"), -float("inf"), 0.0, -2.5, float(d), d + 7.25, d - 1.0]
    for i, v in enumerate(special):
        if 3 * i < flat.numel():
            flat[3 * i] = v
    return disp.to(dtype)


def assert_same(fused: torch.Tensor, vect: torch.Tensor) -> None:
    assert fused.dtype == vect.dtype and fused.shape == vect.shape
    diff = (fused.double() - vect.double()).abs()
    assert torch.equal(fused, vect), f"{int((diff > 0).sum())} values differ, max {diff.max()}"


def both(members, disp, **kw) -> tuple[torch.Tensor, torch.Tensor]:
    return (
        official_target(members, disp, backend="numba", **kw),
        official_target(members, disp, backend="torch", **kw),
    )


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("m,d,h,w", [(1, 48, 3, 11), (2, 64, 4, 7), (9, 192, 3, 9), (9, 40, 5, 13)])
def test_matches_vectorized_multimodal(dtype, m, d, h, w):
    members = multimodal(m, d, h, w, seed=10 * m + d, dtype=dtype)
    disp = labels(1, h, w, d, seed=m, dtype=dtype)
    fused, vect = both(members, disp)
    assert_same(fused, vect)
    assert (fused[:, 0, 0] > 0).any()  # the label clusters are there


@pytest.mark.parametrize("dtype", DTYPES)
def test_matches_vectorized_noisy_softmax(dtype):
    g = torch.Generator().manual_seed(3)
    base = torch.randn(1, 2, 96, 5, 9, generator=g, dtype=torch.float64) * 3
    logits = base + torch.randn(9, 2, 96, 5, 9, generator=g, dtype=torch.float64) * 0.5
    members = logits.softmax(2).to(dtype)
    disp = labels(2, 5, 9, 96, seed=4, dtype=dtype)
    fused, vect = both(list(members.unbind(0)), disp)
    assert_same(fused, vect)


def _pixels(cols: list[list[float]], dtype) -> torch.Tensor:
    """Volume (1, D, 1, P) from P per-pixel lists of length D."""
    return torch.tensor(cols, dtype=dtype).t().reshape(1, len(cols[0]), 1, len(cols))


@pytest.mark.parametrize("dtype", DTYPES)
def test_adversarial_shapes(dtype):
    d = 24
    z = [0.0] * d
    plateau = z.copy()
    plateau[5:12] = [0.1] * 7
    spike = z.copy()
    spike[9] = 0.5
    ties = z.copy()
    ties[4], ties[15] = 0.3, 0.3
    at_zero = z.copy()
    at_zero[0:3] = [0.4, 0.2, 0.05]
    at_last = z.copy()
    at_last[d - 4 :] = [0.05, 0.1, 0.2, 0.4]
    floor = [1.0 / d] * d
    tiny = [1e-5] * d
    exact = z.copy()
    exact[3:7] = [0.001, 0.002, 0.003, 0.004]
    steps = [float((i // 3) % 4) / 40 for i in range(d)]  # plateaus and equal maxima
    cols = [plateau, spike, ties, at_zero, at_last, floor, tiny, exact, z, steps]
    prob = _pixels(cols, dtype)
    members = [prob, prob.roll(1, 1), prob.flip(1), prob.roll(-2, 1), torch.zeros_like(prob)]
    disp = torch.tensor([[[9.0, 0.0, 23.0, float("nan"), 22.0, 4.0, 1.0, 5.0, -1.0, 30.0]]], dtype=dtype)
    for kw in ({}, {"split_rounds": 8, "cluster_rounds": 7, "min_pts": 1}):
        fused, vect = both(members, disp, **kw)
        assert_same(fused, vect)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quantized_volumes(dtype):
    # few levels: plateaus, ties and steps of exactly eps are frequent
    for seed in range(4):
        g = torch.Generator().manual_seed(seed)
        d = 5 + 9 * seed
        q = torch.randint(0, seed + 2, (3, 1, d, 3, 5), generator=g).to(torch.float64)
        members = (q / 1000.0 * (1 + seed)).to(dtype)  # steps of 1e-3 * k: on the eps boundary
        disp = labels(1, 3, 5, d, seed=seed, dtype=dtype)
        fused, vect = both(members, disp, radius=float(seed % 3))
        assert_same(fused, vect)


@pytest.mark.parametrize("dtype", DTYPES)
def test_large_d_and_tiny_d(dtype):
    members = multimodal(2, 300, 2, 5, seed=7, dtype=dtype)
    members[:, :, 280] += 0.5  # the strongest peak beyond bin 256
    disp = torch.full((1, 2, 5), 280.0, dtype=dtype)
    fused, vect = both(members / members.sum(2, keepdim=True), disp)
    assert_same(fused, vect)
    assert (fused[0, 0, 1] > 270).all()
    for d in (1, 2, 3):
        members = multimodal(2, d, 2, 3, seed=d, dtype=dtype)
        disp = labels(1, 2, 3, d, seed=d, dtype=dtype)
        assert_same(*both(members, disp))


@pytest.mark.parametrize("dtype", DTYPES)
def test_knobs(dtype):
    members = multimodal(4, 56, 3, 7, seed=21, dtype=dtype)
    disp = labels(1, 3, 7, 56, seed=22, dtype=dtype)
    for kw in (
        {"split_rounds": 3, "cluster_rounds": 2, "label_repeats": 1, "min_pts": 3},
        {"split_rounds": 7, "cluster_rounds": 8, "label_repeats": 2, "min_pts": 4, "radius": 1.5},
        {"radius": 0.0, "min_pts": 1, "label_weight": 0.7, "label_scale": 1.1, "eps": 0.01},
        {"eps": 0.0, "radius": 6.0, "split_rounds": 9},
    ):
        assert_same(*both(members, disp, **kw))


def test_matches_references_float64():
    members = multimodal(3, 48, 3, 5, seed=31, dtype=torch.float64)
    disp = labels(1, 3, 5, 48, seed=32, dtype=torch.float64)
    kw = {"radius": 2.5, "min_pts": 3, "label_weight": 0.7, "label_scale": 1.1, "label_repeats": 2}
    for split_rounds, cluster_rounds in ((5, 5), (4, 7)):
        fused = official_target(
            members, disp, split_rounds=split_rounds, cluster_rounds=cluster_rounds, backend="numba", **kw
        )
        modes = torch.cat([torch.from_numpy(ref_split(m, rounds=split_rounds)) for m in members], 1)
        ref = ref_cluster(
            modes, disp, radius=2.5, min_pts=3, lw=0.7, ls=1.1, reps=2, rounds=cluster_rounds
        )
        np.testing.assert_allclose(fused.numpy(), ref, rtol=0, atol=1e-10)


def test_independent_of_chunks_and_threads(monkeypatch):
    # the vectorized chain sums have a fixed order, so its result does not depend on the
    # pixel's place in its row chunk or on the thread count; neither does the kernel's
    members = multimodal(9, 64, 6, 11, seed=41)
    disp = labels(1, 6, 11, 64, seed=42)
    fused = official_target(members, disp, backend="numba")
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            assert_same(official_target(members, disp, backend="numba"), fused)
            monkeypatch.setattr(official_clustering, "CHUNK_ELEMENTS", 8 * 46 * 11 * 2)
            assert_same(official_target(members, disp, backend="torch"), fused)
            monkeypatch.undo()
            assert_same(official_target(members, disp, backend="torch"), fused)
    finally:
        torch.set_num_threads(threads)


def test_dispatch_and_inputs(monkeypatch):
    members = multimodal(2, 32, 2, 3, seed=51)
    disp = labels(1, 2, 3, 32, seed=52, dtype=torch.float64)  # cast to float32 like the torch code
    stacked = members.clone()
    fused = official_target(members, disp)
    assert torch.equal(members, stacked)  # input untouched
    assert_same(official_target(list(members.unbind(0)), disp, backend="numba"), fused)
    assert_same(official_target(members, disp, backend="torch"), fused)
    calls = []
    real = official_numba.official_target_numba

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(official_numba, "official_target_numba", spy)
    official_target(members, disp)
    official_target(members, disp, backend="torch")
    official_target(members.half(), disp)  # half precision: the vectorized code
    mixed = [members[0], members[1].double()]
    official_target(mixed, disp)  # members of two dtypes: the vectorized code
    assert len(calls) == 1
    with pytest.raises(ValueError, match="backend"):
        official_target(members.half(), disp, backend="numba")
    with pytest.raises(ValueError, match="one dtype"):
        official_target(mixed, disp, backend="numba")
    with pytest.raises(ValueError, match="disp"):
        official_target(members, disp[:, :1])
    with pytest.raises(ValueError, match="min_pts"):
        official_target(members, disp, min_pts=0)
    with pytest.raises(ValueError, match="member_probs"):
        official_target(members.neg(), disp)
    empty = official_target(members[:, :, :, :0], disp[:, :0], backend="numba")
    assert empty.shape == (1, 5, 3, 0, 3)
