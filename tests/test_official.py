"""Tests of the ``preset="official"`` rules (midas_loss.official).

The references (tests/_official_reference.py) are plain per-pixel loops written from the rules
the docstrings of midas_loss.official state (and as the release's generation.py / train.py
behave), with the documented deviations. An opt-in test runs the release's own functions: set ``MIDAS_RELEASE`` to a
checkout of xxxupeng/MIDAS (commit 98b5a0f); it needs only ``generation.py`` and ``train.py``.
"""

from __future__ import annotations

import ast
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from _official_reference import ref_cluster, ref_split
from hypothesis import given, settings
from hypothesis import strategies as st

import midas_loss.official.clustering as official_clustering
import midas_loss.official.modes as official_modes
from midas_loss.official import (
    official_cluster_modes,
    official_find_modes,
    official_label_correction,
)


def multimodal(d: int, h: int, w: int, seed: int, *, peaks=4, noise=0.02, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    bins = torch.arange(d, dtype=torch.float64).view(1, d, 1, 1)
    p = torch.zeros(1, d, h, w, dtype=torch.float64)
    for _ in range(peaks):
        mu = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64) * (d - 1)
        sc = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64) * 4 + 0.3
        wt = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64)
        p += wt * torch.exp(-(bins - mu).abs() / sc)
    p += torch.rand(1, d, h, w, generator=g, dtype=torch.float64) * noise
    return (p / p.sum(1, keepdim=True)).to(dtype)


def assert_modes_close(ours: torch.Tensor, ref: np.ndarray, *, w_tol, mu_tol, b_tol):
    o = ours.double().numpy()
    np.testing.assert_allclose(o[:, :, 0], ref[:, :, 0], rtol=0, atol=w_tol)
    np.testing.assert_allclose(o[:, :, 1], ref[:, :, 1], rtol=0, atol=mu_tol)
    np.testing.assert_allclose(o[:, :, 2], ref[:, :, 2], rtol=0, atol=b_tol)


# --------------------------------------------------------------------------------------------
# official_find_modes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [48, 192, 257])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_split_matches_reference_on_random_volumes(d, dtype):
    prob = multimodal(d, 5, 6, seed=d, dtype=dtype)
    ours = official_find_modes(prob)
    assert ours.shape == (1, 5, 3, 5, 6) and ours.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 2e-4
    assert_modes_close(ours, ref_split(prob), w_tol=tol / 100, mu_tol=tol * 2, b_tol=tol * 2)


def test_split_batch_rounds_and_row_chunks(monkeypatch):
    prob = torch.cat([multimodal(40, 7, 5, seed=s) for s in (1, 2)])
    whole = official_find_modes(prob, rounds=7)
    monkeypatch.setattr(official_modes, "CHUNK_ELEMENTS", 40 * 5 * 2)  # two rows per chunk
    chunked = official_find_modes(prob, rounds=7)
    assert whole.shape == (2, 7, 3, 7, 5)
    torch.testing.assert_close(whole, chunked, rtol=0, atol=0)
    assert_modes_close(whole, ref_split(prob, rounds=7), w_tol=2e-6, mu_tol=4e-4, b_tol=4e-4)


def _pixels(*cols: list[float]) -> torch.Tensor:
    """Volume (1, D, 1, P) from P per-pixel lists of length D."""
    return torch.tensor(cols, dtype=torch.float32).t().reshape(1, len(cols[0]), 1, len(cols))


def test_split_adversarial_shapes():
    d = 24
    z = [0.0] * d
    plateau = z.copy()
    plateau[5:12] = [0.1] * 7  # flat top, walked over as one mode
    spike = z.copy()
    spike[9] = 0.5
    ties = z.copy()
    ties[4], ties[15] = 0.3, 0.3  # equal peaks: the left one first
    at_zero = z.copy()
    at_zero[0:3] = [0.4, 0.2, 0.05]
    at_last = z.copy()
    at_last[d - 4 :] = [0.05, 0.1, 0.2, 0.4]  # deviation: rising to bin D-1
    floor = [1.0 / d] * d  # one broad floor mode
    tiny = [1e-5] * d  # below eps: all empty
    exact = z.copy()
    exact[3:7] = [0.001, 0.002, 0.003, 0.004]  # diff == eps exactly (float32)
    prob = _pixels(plateau, spike, ties, at_zero, at_last, floor, tiny, exact, z)
    ours = official_find_modes(prob)
    assert_modes_close(ours, ref_split(prob), w_tol=1e-6, mu_tol=1e-4, b_tol=1e-4)
    o = ours[0, :, :, 0]
    torch.testing.assert_close(o[0, :, 0], torch.tensor([0.7, 8.0, 12 / 7]), atol=1e-5, rtol=0)
    torch.testing.assert_close(o[0, :, 1], torch.tensor([0.5, 9.0, 0.0]), atol=1e-5, rtol=0)
    assert o[0, 1, 2] == pytest.approx(4.0) and o[1, 1, 2] == pytest.approx(15.0)
    assert o[0, 0, 3] == pytest.approx(0.65, abs=1e-6)
    assert o[0, 0, 4] == pytest.approx(0.75, abs=1e-6)  # the D-1 peak yields its mode
    assert o[0, 1, 4] == pytest.approx(
        (0.1 * 21 + 0.2 * 22 + 0.4 * 23 + 0.05 * 20) / 0.75, abs=1e-4
    )
    assert o[0, 0, 5] == pytest.approx(1.0, abs=1e-6)
    empty = torch.tensor([0.0, 0.0, 1.0]).view(1, 3)
    torch.testing.assert_close(o[:, :, 6], empty.expand(5, 3))
    torch.testing.assert_close(o[:, :, 8], empty.expand(5, 3))
    # every round runs whatever the peak height: later rounds take the floor around the peak
    assert (o[1:, 0, 1] == 0).all()


def test_split_ignores_d_over_256_wraparound():
    # deviation: no uint8 index casts; a peak beyond bin 256 is found where it is
    d = 300
    p = torch.zeros(1, d, 1, 1)
    p[0, 270:275, 0, 0] = torch.tensor([0.1, 0.2, 0.4, 0.2, 0.1])
    o = official_find_modes(p)[0, 0, :, 0, 0]
    torch.testing.assert_close(o, torch.tensor([1.0, 272.0, 0.8]), atol=1e-5, rtol=0)


def test_split_small_d_and_empty():
    for d in (1, 2, 3):
        prob = multimodal(d, 3, 3, seed=d)
        assert_modes_close(
            official_find_modes(prob), ref_split(prob), w_tol=1e-6, mu_tol=1e-5, b_tol=1e-5
        )
    assert official_find_modes(torch.zeros(0, 10, 3, 3)).shape == (0, 5, 3, 3, 3)
    assert official_find_modes(torch.zeros(1, 10, 0, 3)).shape == (1, 5, 3, 0, 3)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_split_half_precision(dtype):
    prob = multimodal(48, 4, 4, seed=7)
    half = prob.to(dtype)
    ours = official_find_modes(half)
    assert ours.dtype == dtype
    ref = ref_split(half.float())  # processed in float32
    assert_modes_close(ours.float(), ref, w_tol=4e-3, mu_tol=0.25, b_tol=0.05)


def test_split_does_not_modify_input():
    prob = multimodal(30, 3, 4, seed=3)
    copy = prob.clone()
    official_find_modes(prob)
    assert torch.equal(prob, copy)


def test_split_bad_input():
    with pytest.raises(
        ValueError, match=r"prob: expected a 4-D tensor \(B, D, H, W\), got shape \(3, 4\)"
    ):
        official_find_modes(torch.rand(3, 4))
    with pytest.raises(TypeError, match="prob: expected a floating-point tensor"):
        official_find_modes(torch.ones(1, 4, 2, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="prob: expected non-negative probabilities"):
        official_find_modes(-torch.rand(1, 4, 2, 2))
    with pytest.raises(ValueError, match="prob: expected finite values, got 1 NaN/inf"):
        official_find_modes(torch.tensor(float("nan")).expand(1, 1, 1, 1).clone())
    with pytest.raises(ValueError, match="rounds: expected a value >= 1, got 0"):
        official_find_modes(torch.rand(1, 4, 2, 2), rounds=0)
    with pytest.raises(ValueError, match=r"eps: expected a value >= 0\.0, got -1"):
        official_find_modes(torch.rand(1, 4, 2, 2), eps=-1)


@settings(max_examples=25, deadline=None)
@given(
    d=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    levels=st.integers(1, 6),
)
def test_split_property_quantized_volumes(d, seed, levels):
    # quantized values make plateaus, ties and exact-eps steps frequent
    g = torch.Generator().manual_seed(seed)
    q = torch.randint(0, levels + 1, (1, d, 2, 3), generator=g).float()
    prob = q / max(float(q.sum()), 1.0) * 6
    ours = official_find_modes(prob)
    assert_modes_close(ours, ref_split(prob), w_tol=1e-6, mu_tol=1e-4, b_tol=1e-4)
    w = ours[:, :, 0]
    assert (w.sum(1) <= prob.double().sum(1) + 1e-5).all()
    assert ((ours[:, :, 1] >= 0) & (ours[:, :, 1] <= d - 1 + 1e-4)).all() and (
        ours[:, :, 2] >= 0
    ).all()


# --------------------------------------------------------------------------------------------
# official_cluster_modes
# --------------------------------------------------------------------------------------------


def member_modes(d: int, h: int, w: int, members: int, seed: int) -> torch.Tensor:
    return torch.cat(
        [official_find_modes(multimodal(d, h, w, seed=seed + m, peaks=3)) for m in range(members)],
        dim=1,
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cluster_matches_reference(dtype):
    modes = member_modes(64, 4, 5, members=3, seed=11).to(dtype)
    g = torch.Generator().manual_seed(0)
    disp = (torch.rand(1, 4, 5, generator=g) * 63).to(dtype)
    disp[0, 0, 0] = float("nan")
    disp[0, 0, 1] = float("inf")
    disp[0, 1, 0] = 80.0  # finite, outside [0, D): clustered like any label
    ours = official_cluster_modes(modes, disp)
    assert ours.shape == (1, 5, 3, 4, 5) and ours.dtype == dtype
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    assert_modes_close(ours, ref_cluster(modes, disp), w_tol=tol, mu_tol=tol * 10, b_tol=tol)
    empty = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).view(1, 3)
    for r, c in ((0, 0), (0, 1)):
        torch.testing.assert_close(ours[0, :, :, r, c], empty.expand(5, 3))


def test_cluster_hand_made_cases():
    # one pixel per column; member slots (w, mu, b), label disparity per pixel
    e = (0.0, 0.0, 1.0)
    cols = [
        # label cluster with a member at 2 bins, a lone far member (rejected singleton), a pair
        [(0.5, 12.0, 1.0), (0.2, 40.0, 2.0), (0.3, 60.0, 1.0), (0.3, 62.5, 3.0), e],
        # empty slots near mu = 0 and a member at mu = 1: the empties never join (deviation)
        [(0.4, 1.0, 1.0), e, e, e, e],
        # clusters above 192: no sentinel merging (deviation)
        [(0.4, 200.0, 1.0), (0.4, 188.0, 1.0), e, e, e],
        # tie on w between a member and the label: the member seeds first
        [(1.0, 30.0, 2.0), (0.2, 31.0, 1.0), e, e, e],
    ]
    modes = torch.tensor(cols, dtype=torch.float64).permute(1, 2, 0).reshape(1, 5, 3, 1, 4)
    disp = torch.tensor([[[10.0, 2.0, 210.0, 90.0]]], dtype=torch.float64)
    ours = official_cluster_modes(modes, disp)
    ref = ref_cluster(modes, disp)
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-12)
    o = ours[0, :, :, 0]
    # pixel 0: label (x3) + member at 12 -> mean over 4 points; 40 alone is rejected but uses
    # a slot; (60, 62.5) kept; the fused mu is NOT reset to the label
    np.testing.assert_allclose(o[0, :, 0].numpy(), [(3 + 0.5) / 4, (30 + 12) / 4, (2.4 + 1) / 4])
    np.testing.assert_allclose(o[1, :, 0].numpy(), [0.3, 61.25, 2.0])
    np.testing.assert_allclose(o[2, :, 0].numpy(), [0.0, 0.0, 1.0])
    assert o[3:, 0, 0].abs().sum() == 0 and (o[3:, 2, 0] == 1).all()
    np.testing.assert_allclose(o[0, :, 1].numpy(), [(3 + 0.4) / 4, (6 + 1) / 4, (2.4 + 1) / 4])
    # pixel 2: the label at 210 stays alone (the release's 192 sentinel would pull in 200);
    # 200 and 188 are rejected singletons
    np.testing.assert_allclose(o[0, :, 2].numpy(), [1.0, 210.0, 0.8])
    np.testing.assert_allclose(o[1:3, :, 2].numpy(), [[0.0, 0.0, 1.0]] * 2)
    np.testing.assert_allclose(o[0, :, 3].numpy(), [0.6, 30.5, 1.5])  # member seed, no label
    np.testing.assert_allclose(o[1, :, 3].numpy(), [1.0, 90.0, 0.8])


def test_cluster_knobs_and_exhaustion():
    modes = member_modes(48, 3, 3, members=2, seed=5)
    disp = torch.full((1, 3, 3), 20.0)
    kw = dict(radius=1.5, min_pts=4, label_weight=0.7, label_scale=1.1, label_repeats=2, rounds=8)
    ours = official_cluster_modes(modes, disp, **kw)
    assert ours.shape == (1, 8, 3, 3, 3)
    assert_modes_close(
        ours,
        ref_cluster(modes, disp, lw=0.7, ls=1.1, reps=2, radius=1.5, min_pts=4, rounds=8),
        w_tol=1e-5,
        mu_tol=1e-4,
        b_tol=1e-5,
    )


def test_cluster_does_not_modify_input_and_half():
    modes = member_modes(40, 3, 3, members=2, seed=9)
    disp = torch.full((1, 3, 3), 15.5)
    copy = modes.clone()
    ref = official_cluster_modes(modes, disp)
    assert torch.equal(modes, copy)
    half = official_cluster_modes(modes.half(), disp.half())
    assert half.dtype == torch.float16
    torch.testing.assert_close(half.float(), ref, atol=0.06, rtol=0.01)


def test_cluster_row_chunks(monkeypatch):
    modes = member_modes(40, 6, 4, members=2, seed=2)
    disp = torch.rand(1, 6, 4) * 39
    whole = official_cluster_modes(modes, disp)
    monkeypatch.setattr(official_clustering, "CHUNK_ELEMENTS", 8 * 11 * 4)  # one row per chunk
    torch.testing.assert_close(official_cluster_modes(modes, disp), whole, rtol=0, atol=1e-5)


def test_cluster_bad_input():
    modes = torch.rand(1, 4, 3, 2, 2)
    with pytest.raises(ValueError, match=r"modes: expected 3 channels \(w, mu, b\)"):
        official_cluster_modes(torch.rand(1, 4, 2, 2, 2), torch.rand(1, 2, 2))
    with pytest.raises(
        ValueError, match=r"disp: expected shape \(B, H, W\) = \(1, 2, 2\), got \(1, 2, 3\)"
    ):
        official_cluster_modes(modes, torch.rand(1, 2, 3))
    with pytest.raises(ValueError, match="modes: expected finite values"):
        official_cluster_modes(modes * float("nan"), torch.rand(1, 2, 2))
    with pytest.raises(ValueError, match="min_pts: expected a value >= 1, got 0"):
        official_cluster_modes(modes, torch.rand(1, 2, 2), min_pts=0)
    with pytest.raises(TypeError, match="label_repeats: expected an integer"):
        official_cluster_modes(modes, torch.rand(1, 2, 2), label_repeats=2.5)
    with pytest.raises(ValueError, match=r"label_scale: expected a value > 0\.0, got 0"):
        official_cluster_modes(modes, torch.rand(1, 2, 2), label_scale=0)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1), n=st.integers(0, 12), spread=st.sampled_from([4.0, 12.0, 40.0])
)
def test_cluster_property_random_points(seed, n, spread):
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(1, n, 1, 2, 3, generator=g, dtype=torch.float64)
    w = w * (torch.rand(w.shape, generator=g, dtype=torch.float64) > 0.3)  # some empty slots
    mu = torch.round(torch.rand(w.shape, generator=g, dtype=torch.float64) * spread * 2) / 2
    b = torch.rand(w.shape, generator=g, dtype=torch.float64) + 0.2
    modes = torch.cat([w, torch.where(w > 0, mu, 0.0), torch.where(w > 0, b, 1.0)], dim=2)
    disp = torch.round(torch.rand(1, 2, 3, generator=g, dtype=torch.float64) * spread * 2) / 2
    ours = official_cluster_modes(modes, disp)
    np.testing.assert_allclose(ours.numpy(), ref_cluster(modes, disp), atol=1e-12)
    # the label (largest weight) is always kept, in slot 0 unless a member weighs 1 too
    assert (ours[:, 0, 0] > 0).all()


# --------------------------------------------------------------------------------------------
# official_label_correction
# --------------------------------------------------------------------------------------------


def test_label_correction_matches_rule():
    g = torch.Generator().manual_seed(1)
    params = torch.rand(2, 5, 3, 3, 4, generator=g, dtype=torch.float64)
    disp = torch.rand(2, 3, 4, generator=g, dtype=torch.float64) * 50
    disp[1, 2, 3] = float("inf")
    copy = params.clone()
    out = official_label_correction(params, disp)
    assert torch.equal(params, copy)
    p = params.numpy()
    w0, others, b0 = p[:, 0, 0], p[:, 1:, 0].sum(1), p[:, 0, 2]
    finite = np.isfinite(disp.numpy())
    np.testing.assert_allclose(out[:, 0, 0].numpy(), np.where(finite, np.maximum(w0, others), 0))
    np.testing.assert_allclose(out[:, 0, 1].numpy(), np.where(finite, disp.numpy(), 0))
    np.testing.assert_allclose(out[:, 0, 2].numpy(), np.clip(b0 - b0.mean() + 0.8, 0.6, 1.0))
    torch.testing.assert_close(out[:, 1:], params[:, 1:])
    wide = official_label_correction(params, disp, scale_range=(0.5, 1.5))
    np.testing.assert_allclose(wide[:, 0, 2].numpy(), np.clip(b0 - b0.mean() + 1.0, 0.5, 1.5))
    centred = official_label_correction(params, disp, label_scale=0.7)
    np.testing.assert_allclose(centred[:, 0, 2].numpy(), np.clip(b0 - b0.mean() + 0.7, 0.6, 1.0))
    half = official_label_correction(params.half(), disp.half())
    assert half.dtype == torch.float16


# --------------------------------------------------------------------------------------------
# opt-in: the release's own functions
# --------------------------------------------------------------------------------------------


def _release_functions() -> dict:
    root = os.environ.get("MIDAS_RELEASE")
    if not root:
        pytest.skip("set MIDAS_RELEASE to a checkout of xxxupeng/MIDAS to run the release")
    ns: dict = {"torch": torch, "F": torch.nn.functional}
    wanted = {
        "generation.py": ("mode_fit", "mode_split", "mode_clustering"),
        "train.py": ("mode_correction",),
    }
    for name, funcs in wanted.items():
        path = Path(root) / name
        if not path.is_file():
            pytest.skip(f"MIDAS_RELEASE={root} has no {name}")
        tree = ast.parse(path.read_text())
        # only the function definitions: the scripts' bodies load models and data sets
        body = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in funcs]
        code = compile(ast.Module(body=body, type_ignores=[]), str(path), "exec")
        space = dict(ns)
        exec(code, space)  # the user's own checkout of the release
        for f in funcs:
            ns[(name, f)] = space[f]
    return ns


def _release_volume(d: int, h: int, w: int, seed: int) -> torch.Tensor:
    """Random multi-modal volume outside the deviation cases: nothing at bin D-1 (no argmax
    there), nothing below bin 2 * radius (no mode can chain to the empty slots at mu = 0)."""
    p = multimodal(d, h, w, seed=seed, peaks=4)
    p[:, :8] = 0
    p[:, -1] = 0
    return p / p.sum(1, keepdim=True)


@pytest.mark.parametrize("d", [48, 192, 256])
def test_release_mode_split(d):
    rel = _release_functions()
    prob = _release_volume(d, 12, 10, seed=100 + d)
    theirs = rel[("generation.py", "mode_split")](prob.clone())
    ours = official_find_modes(prob)[0]
    assert theirs.shape == ours.shape
    assert_modes_close(
        ours[None], theirs[None].double().numpy(), w_tol=1e-6, mu_tol=3e-4, b_tol=3e-4
    )


def test_release_mode_split_deviation_at_last_bin():
    rel = _release_functions()
    prob = torch.zeros(1, 20, 1, 1)
    prob[0, 15:, 0, 0] = torch.tensor([0.05, 0.1, 0.15, 0.3, 0.4])
    theirs = rel[("generation.py", "mode_split")](prob.clone())
    torch.testing.assert_close(theirs[:, :, 0, 0], torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3))
    assert official_find_modes(prob)[0, 0, 0, 0, 0] == pytest.approx(1.0)


def test_release_pipeline_and_correction():
    rel = _release_functions()
    d, h, w, members = 192, 8, 9, 4
    vols = [_release_volume(d, h, w, seed=7 * m) for m in range(members)]
    g = torch.Generator().manual_seed(3)
    disp = 20 + torch.rand(1, h, w, generator=g) * 150
    split, cluster = rel[("generation.py", "mode_split")], rel[("generation.py", "mode_clustering")]
    pts = torch.cat([split(v.clone()) for v in vols])
    gt = torch.stack((torch.ones_like(disp), disp, torch.ones_like(disp) * 0.8), dim=1).repeat(
        3, 1, 1, 1
    )
    theirs = cluster(torch.cat((pts, gt)), radius=3, minpts=2, max_mode_number=5)
    ours = official_cluster_modes(torch.cat([official_find_modes(v) for v in vols], 1), disp)[0]
    assert theirs.shape == ours.shape
    real = theirs[:, 0] > 0  # the release writes weightless copies in exhausted rounds
    assert torch.equal(real, ours[:, 0] > 0)
    torch.testing.assert_close(ours[:, 0], theirs[:, 0], atol=2e-6, rtol=0)
    for c in (1, 2):
        torch.testing.assert_close(ours[:, c][real], theirs[:, c][real], atol=5e-4, rtol=0)
    # training-time correction of slot 0 (the release works in place on a batch)
    corr = rel[("train.py", "mode_correction")]
    theirs_c = corr(theirs.clone()[None], disp)
    ours_c = official_label_correction(ours[None], disp)
    torch.testing.assert_close(ours_c[:, 0, :2], theirs_c[:, 0, :2], atol=2e-6, rtol=0)
    torch.testing.assert_close(ours_c[:, 0, 2], theirs_c[:, 0, 2], atol=2e-3, rtol=0)


# --------------------------------------------------------------------------------------------
# the accelerator's schedule (MIDAS_SCHEDULE=device): the same comparisons
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_device_schedule_matches_references(monkeypatch, dtype):
    # the vectorized code takes the accelerator's arrangement (midas_loss.official._device_*)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    for d in (48, 192, 257):
        test_split_matches_reference_on_random_volumes(d, dtype)
    test_cluster_matches_reference(dtype)
    if dtype == torch.float32:
        test_split_batch_rounds_and_row_chunks(monkeypatch)
        test_split_adversarial_shapes()
        test_split_ignores_d_over_256_wraparound()
        test_split_small_d_and_empty()
        test_split_half_precision(torch.float16)
        test_split_does_not_modify_input()
        test_cluster_hand_made_cases()
        test_cluster_knobs_and_exhaustion()
        test_cluster_does_not_modify_input_and_half()
        test_cluster_row_chunks(monkeypatch)


def test_device_schedule_matches_release(monkeypatch):
    _release_functions()  # opt-in, as above
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    for d in (48, 192, 256):
        test_release_mode_split(d)
    test_release_mode_split_deviation_at_last_bin()
    test_release_pipeline_and_correction()
