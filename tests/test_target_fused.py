"""The fused compiled target (paper preset, numba backend) against the unfused path (find_modes
then cluster_modes, bit for bit) and against the per-pixel references (Algorithm 1 in numpy,
scikit-learn's DBSCAN)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from _backends import needs_numba
from _reference import algorithm1, cluster_reference
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss import cluster_modes, find_modes, midas_target

pytestmark = needs_numba

RNG = np.random.default_rng(11)
DTYPES = [torch.float64, torch.float32]
#: Labels that give no target, on the bin edges, and inside.
LABELS = [float("nan"), float("inf"), float("-inf"), -1.0, -1e-9, 0.0, 0.5]


def members_of(m: int, b: int, d: int, h: int, w: int, *, noise: float = 0.3) -> list[torch.Tensor]:
    """M correlated multi-modal volumes (softmax of a Laplacian bump, a second bump and noise)."""
    base = RNG.uniform(0, d, (b, 1, h, w))
    bins = np.arange(d, dtype=np.float64).reshape(1, d, 1, 1)
    out = []
    for _ in range(m):
        first = -np.abs(bins - base - RNG.normal(0, 2, (b, 1, h, w))) / 1.5
        second = 0.5 * np.exp(-np.abs(bins - RNG.uniform(0, d, (b, 1, h, w))))
        logits = torch.from_numpy(first + second + RNG.normal(0, noise, (b, d, h, w)))
        out.append(torch.softmax(logits, 1))
    return out


def labels_of(b: int, h: int, w: int, d: int) -> torch.Tensor:
    disp = torch.from_numpy(RNG.uniform(0, d, (b, h, w)))
    specials = [*LABELS, d - 1.0, d - 1e-6, float(d), d + 3.0]
    flat = disp.view(-1)
    flat[: len(specials)] = torch.tensor(specials[: flat.numel()], dtype=torch.float64)
    return disp


def unfused(members, disp, **kw) -> torch.Tensor:
    """find_modes on every member, then cluster_modes (both compiled)."""
    d = members[0].shape[1]
    modes = [
        find_modes(m, eps=kw.get("eps", 1e-3), sigma=kw.get("sigma", 1e-3), max_modes=kw.get("max_modes"),
                   backend="numba")
        for m in members
    ]
    options = {k: v for k, v in kw.items() if k not in ("eps", "sigma", "max_modes")}
    return cluster_modes(modes, disp, d, backend="numba", **options)


def assert_same(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.shape == b.shape and a.dtype == b.dtype
    assert torch.equal(a, b), (a - b).abs().max()


def reference(members, disp, max_modes=None, max_clusters=None, **kw) -> dict:
    """Per pixel: Algorithm 1 on every member (first ``max_modes``), then scikit-learn's DBSCAN."""
    b_, d, h, w = members[0].shape
    out = {}
    for b, y, x in itertools.product(range(b_), range(h), range(w)):
        pts = []
        for m in members:
            pts += algorithm1(m[b, :, y, x].numpy())[:max_modes]
        label = float(disp[b, y, x].to(members[0].dtype))  # the label in the compute dtype
        out[b, y, x] = cluster_reference(pts, label, d, **kw)[:max_clusters]
    return out


def assert_matches_reference(got: torch.Tensor, ref: dict, atol: float) -> None:
    assert got.shape[1] >= max(len(v) for v in ref.values())
    for (b, y, x), clusters in ref.items():
        pix = got[b, :, :, y, x].double().numpy()
        if clusters:
            np.testing.assert_allclose(pix[: len(clusters)], np.array(clusters), rtol=0, atol=atol)
        np.testing.assert_array_equal(pix[len(clusters) :], np.tile([0.0, 0.0, 1.0], (len(pix) - len(clusters), 1)))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("m", [1, 2, 9])
def test_every_argument_combination_matches_unfused(m: int, dtype: torch.dtype) -> None:
    members = [v.to(dtype) for v in members_of(m, 2, 24, 3, 35)]
    disp = labels_of(2, 3, 35, 24)
    for max_modes, max_clusters, drop_noise, min_pts, radius in itertools.product(
        [None, 1, 3], [None, 1, 2], [True, False], [1, 2, 3], [0.5, 3.0]
    ):
        kw = dict(max_modes=max_modes, max_clusters=max_clusters, drop_noise=drop_noise, min_pts=min_pts,
                  radius=radius)
        assert_same(midas_target(members, disp, backend="numba", **kw), unfused(members, disp, **kw))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("spill_per_pixel", [0, 4, 1000])
def test_noisy_volumes_many_modes_and_clusters(
    dtype: torch.dtype, spill_per_pixel: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # ~20 modes per member and pixel; without noise dropping and with a small radius every
    # mode is a cluster, more than the first pass's slots: the further slots come from the
    # rows' spill lists, or from the second pass for rows whose list overflows (every such
    # row with no spill capacity, some with 4 per pixel, none with a large one).
    monkeypatch.setattr("midas_loss.kernels.target_numba.SPILL_PER_PIXEL", spill_per_pixel)
    members = [v.to(dtype) for v in members_of(9, 2, 96, 5, 33, noise=1.5)]
    disp = labels_of(2, 5, 33, 96)
    for kw in (dict(), dict(drop_noise=False, radius=0.5), dict(min_pts=3, radius=0.5, drop_noise=False),
               dict(eps=0.0, sigma=0.0, drop_noise=False, radius=0.5), dict(label_weight=2.5, label_scale=0.3)):
        got = midas_target(members, disp, backend="numba", **kw)
        assert_same(got, unfused(members, disp, **kw))
    assert got.shape[1] > 0
    wide = midas_target(members, disp, backend="numba", drop_noise=False, radius=0.5)
    assert wide.shape[1] > 16  # the second pass ran


def _cancelling_volume(d: int = 24, h: int = 3, w: int = 16) -> torch.Tensor:
    """Float64 (1, D, H, W): a peak at every odd bin and a huge bin 1. Pixel-wide float64
    prefix sums (before 0.1.0.dev1) cancelled here, and the small modes' mu came out far off
    their bins and often out of bin order; direct interval sums keep each mu in its interval."""
    x = RNG.uniform(1, 100, (1, d, h, w))
    x[:, 1] = 1e17
    x[:, ::2] *= 0.01
    return torch.from_numpy(x)


def test_bin_order_where_mu_increases() -> None:
    # With min_pts <= 2 the fused kernel may take a member's modes in bin order (the
    # clustering sorts them by mu, and distinct mu sort alike from either order); it does so
    # only where their mu increases strictly in bin order, and ranks them otherwise. With
    # direct interval sums every mu lies in its own interval, and the intervals are disjoint,
    # so bin order is always increasing, even where pixel-wide sums cancelled.
    from midas_loss.kernels.modes_numba import (
        _DE_BRUIJN_TABLE,
        _block_modes,
        _modes_scratch,
    )

    prob = _cancelling_volume()
    _, d, h, w = prob.shape
    ranked = find_modes(prob, eps=0.0, sigma=0.0, backend="numba")  # extraction order
    x = prob.numpy()
    scratch = _modes_scratch(d, w, x)
    res, kept = np.empty((d, 3, w)), np.empty(w, np.int64)
    cols = np.full(1, -1, np.int64)
    seen = {True: 0, False: 0}
    for y in range(h):
        _block_modes(x, 0, y, 0, cols, w, 0.0, 0.0, d, True, scratch, res, kept, _DE_BRUIJN_TABLE)
        for j in range(w):
            n = int(kept[j])
            mine, theirs = res[:n, :, j], ranked[0, :n, :, y, j].numpy()
            in_bin_order = bool(np.all(np.diff(mine[:, 1]) > 0))
            seen[in_bin_order] += 1
            # The same modes, in bin order: each mu within its own hill.
            assert sorted(map(tuple, mine)) == sorted(map(tuple, theirs))
            peaks = np.flatnonzero(_peaks_of(x[0, :, y, j]))
            assert np.all(np.floor(mine[:, 1]) >= np.concatenate([[0], peaks[:-1] + 1]))
            assert np.all(mine[:, 1] <= np.concatenate([peaks[1:] - 1, [d - 1]]))
    assert seen == {True: h * w, False: 0}


def _peaks_of(p: np.ndarray) -> np.ndarray:
    """Peak flags of one pixel with eps = sigma = 0 (strictly above both neighbours here)."""
    left = np.concatenate([[-np.inf], p[:-1]])
    right = np.concatenate([p[1:], [-np.inf]])
    return (p > 0) & (p >= left) & (p >= right)


@pytest.mark.parametrize("seed", [2, 3, 9])
def test_modes_out_of_bin_order_after_cancellation(seed: int) -> None:
    # Cancelling volumes where the chains' sums depend on the order of a member's modes (ties
    # in mu): taken in bin order, these pixels would differ from the unfused path.
    rng = np.random.default_rng(seed)
    d = int(rng.integers(8, 40))
    x = rng.uniform(1, 100, (1, d, 4, 16)) * rng.uniform(0.5, 2, (1, d, 4, 16))
    x[:, int(rng.integers(1, 4))] = 10.0 ** rng.uniform(12, 18)
    x[:, ::2] *= 0.01
    members = [torch.from_numpy(x * s) for s in (1.0, 1.5, 0.7)]
    disp = torch.full((1, 4, 16), 1.0, dtype=torch.float64)
    for kw in (dict(radius=100.0), dict(radius=1e30, drop_noise=False), dict(min_pts=1, radius=100.0)):
        kw.update(eps=0.0, sigma=0.0)
        assert_same(midas_target(members, disp, backend="numba", **kw), unfused(members, disp, **kw))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(max_modes=1, min_pts=1, radius=0.5),
        dict(max_modes=3, max_clusters=2, drop_noise=False),
        dict(min_pts=3, radius=2.5),
        dict(min_pts=3, radius=0.5, drop_noise=False, max_clusters=1),
    ],
)
def test_matches_per_pixel_reference(kw: dict, dtype: torch.dtype) -> None:
    # Against scikit-learn the radius avoids gaps that are whole numbers: a one-bin mode's mu is
    # (q * d) / q in the kernels and d in the reference, which may differ by one rounding, so a
    # gap of exactly ``radius`` between such modes may be in reach for one and not the other.
    members = [v.to(dtype) for v in members_of(3, 2, 32, 3, 5)]
    disp = labels_of(2, 3, 5, 32)
    got = midas_target(members, disp, backend="numba", **kw)
    opts = {k: v for k, v in kw.items() if k != "max_modes"}
    ref = reference(members, disp, max_modes=kw.get("max_modes"), **opts)
    # float32: the modes and cluster means are rounded to float32 (mu < 32).
    assert_matches_reference(got, ref, atol=1e-9 if dtype == torch.float64 else 2e-5)
    assert_same(got, unfused(members, disp, **kw))


def adversarial(d: int) -> np.ndarray:
    """(1, D, 2, 5) pixels: zero, plateaus, ties, peaks at bins 0 and D - 1, a spike train."""
    v = np.zeros((1, d, 2, 5))
    v[0, :, 0, 1] = 0.25  # one plateau over every bin
    v[0, 0, 0, 2] = 1.0  # a peak at bin 0
    v[0, -1, 0, 3] = 1.0  # a peak at bin D - 1
    v[0, ::2, 0, 4] = 0.5  # equal peaks: ties broken by bin
    v[0, 3:7, 1, 0] = 0.5
    v[0, 9:13, 1, 0] = 0.5  # two equal plateaus
    v[0, :, 1, 1] = np.abs(np.arange(d) - d // 2)  # a valley: peaks at both ends
    v[0, :, 1, 2] = np.minimum(np.arange(d), 6) % 3  # shared valleys
    v[0, 1, 1, 3] = 0.001  # exactly eps: no peak
    v[0, 5, 1, 4] = 0.0011
    v[0, 6, 1, 4] = 0.0011  # a tie just above eps
    return v


@pytest.mark.parametrize("dtype", DTYPES)
def test_adversarial_shapes_and_labels(dtype: torch.dtype) -> None:
    d = 24
    vol = adversarial(d)
    members = [torch.from_numpy(vol).to(dtype), torch.from_numpy(vol[..., ::-1].copy()).to(dtype)]
    specials = [*LABELS, d - 1.0, float(d), 1e9]  # one per pixel, then shifted
    for shift in (0, 5):
        disp = torch.tensor(specials[shift:] + specials[:shift], dtype=torch.float64).view(1, 2, 5)
        for kw in (dict(), dict(min_pts=3, drop_noise=False), dict(min_pts=3, radius=2.5),
                   dict(max_modes=1, radius=0.5, min_pts=1)):
            got = midas_target(members, disp, backend="numba", **kw)
            assert_same(got, unfused(members, disp, **kw))
            if dtype == torch.float64 and kw.get("radius") in (0.5, 2.5):  # see above
                opts = {k: v for k, v in kw.items() if k != "max_modes"}
                ref = reference(members, disp, max_modes=kw.get("max_modes"), **opts)
                assert_matches_reference(got, ref, atol=1e-9)
    # Every pixel labelled inside: the adversarial pixels' targets are not all empty.
    disp = torch.full((1, 2, 5), 12.0, dtype=torch.float64)
    got = midas_target(members, disp, backend="numba", min_pts=3, radius=2.5)
    assert_same(got, unfused(members, disp, min_pts=3, radius=2.5))
    if dtype == torch.float64:
        assert_matches_reference(got, reference(members, disp, min_pts=3, radius=2.5), atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    st.integers(1, 3),
    st.lists(st.sampled_from([0.0, 0.001, 0.002, 0.05, 0.3, 0.3, 1.0]), min_size=12 * 3 * 2, max_size=12 * 3 * 2),
    st.lists(st.sampled_from([*LABELS, 2.0, 5.5, 11.0, 11.9, 12.0]), min_size=6, max_size=6),
    st.sampled_from([None, 1, 3]),
    st.sampled_from([None, 1, 2]),
    st.booleans(),
    st.sampled_from([1, 2, 3]),
    st.sampled_from([0.5, 2.5, 3.0]),
    st.sampled_from(DTYPES),
)
def test_random_small_volumes(m, values, labels, max_modes, max_clusters, drop_noise, min_pts, radius, dtype):
    # Few distinct values: plateaus, ties, values at eps; D = 12, (1, 2, 3) pixels, member j
    # the volume rolled by j bins.
    base = torch.tensor(values, dtype=torch.float64).view(2, 12, 1, 3)[:1].expand(1, 12, 2, 3).clone()
    base[0, :, 1] = torch.tensor(values, dtype=torch.float64).view(2, 12, 3)[1]
    members = [torch.roll(base, j, 1).to(dtype) for j in range(m)]
    disp = torch.tensor(labels, dtype=torch.float64).view(1, 2, 3)
    kw = dict(max_modes=max_modes, max_clusters=max_clusters, drop_noise=drop_noise, min_pts=min_pts, radius=radius)
    got = midas_target(members, disp, backend="numba", **kw)
    assert_same(got, unfused(members, disp, **kw))
    if dtype == torch.float64 and radius != 3.0:  # whole-number gaps: see the test above
        opts = {k: v for k, v in kw.items() if k != "max_modes"}
        assert_matches_reference(got, reference(members, disp, max_modes=max_modes, **opts), atol=1e-9)


def test_input_forms_and_empty_images() -> None:
    members = members_of(3, 2, 40, 4, 9)
    disp = labels_of(2, 4, 9, 40)
    want = unfused(members, disp)
    assert_same(midas_target(torch.stack(members), disp, backend="numba"), want)  # stacked
    strided = [torch.from_numpy(m.numpy().transpose(0, 1, 3, 2).copy()).transpose(2, 3) for m in members]
    assert not strided[0].is_contiguous()
    assert_same(midas_target(strided, disp, backend="numba"), want)
    assert_same(midas_target(members, disp.float(), backend="numba"), unfused(members, disp.float()))
    # Members of two dtypes: the unfused path (the modes promote to float64).
    mixed = [members[0].float(), *members[1:]]
    assert_same(midas_target(mixed, disp, backend="numba"), unfused(mixed, disp))
    # backend="torch" runs the vectorized code (same result to float64 rounding).
    torch.testing.assert_close(midas_target(members, disp, backend="torch"), want, rtol=0, atol=1e-9)
    for shape in [(2, 40, 0, 5), (2, 40, 3, 0), (0, 40, 3, 5)]:
        empty = [torch.rand(shape, dtype=torch.float64) for _ in range(2)]
        lab = torch.zeros(shape[0], shape[2], shape[3], dtype=torch.float64)
        for mc in (None, 2):
            assert_same(midas_target(empty, lab, backend="numba", max_clusters=mc), unfused(empty, lab, max_clusters=mc))
    # No label anywhere: no slots (max_clusters=None) or empty ones.
    nolab = torch.full_like(disp, float("nan"))
    assert midas_target(members, nolab, backend="numba").shape[1] == 0
    assert_same(midas_target(members, nolab, backend="numba", max_clusters=2), unfused(members, nolab, max_clusters=2))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(eps=-1.0), "eps"),
        (dict(sigma=-1.0), "sigma"),
        (dict(max_modes=0), "max_modes"),
        (dict(radius=-1.0), "radius"),
        (dict(min_pts=0), "min_pts"),
        (dict(label_weight=0.0), "label_weight"),
        (dict(label_scale=0.0), "label_scale"),
        (dict(max_clusters=0), "max_clusters"),
        (dict(eps=-1.0, radius=-1.0), "eps"),  # the order of the unfused checks
    ],
)
def test_argument_errors_as_unfused(kw: dict, match: str) -> None:
    members = members_of(2, 1, 16, 2, 3)
    disp = labels_of(1, 2, 3, 16)
    with pytest.raises(ValueError, match=f"^{match}: "):
        midas_target(members, disp, backend="numba", **kw)
    with pytest.raises(ValueError, match=r'backend: "numba" takes float32/float64 CPU tensors, got torch\.float16'):
        midas_target(members, disp.half(), backend="numba")
