"""The paper preset against the per-pixel reference at scale: 0 mismatches on every pixel.

Noisy ensembles whose tails hold many one-bin modes, whose mu are integers: DBSCAN's test
``|mu_i - mu_j| <= radius`` (radius 3) meets such spacings all the time, so a mu that is off
its bin by one rounding error joins or splits a chain. Before 0.1.0.dev1 the interval sums came
from pixel-wide prefix sums and about 5 % of these pixels differed from the reference.

The reference (tests/_reference.py) is Algorithm 1 with direct interval sums, its modes rounded
to the dtype ``find_modes`` returns (a float32 volume's modes are float32), then
scikit-learn's ``DBSCAN(eps=3, min_samples=2)`` along mu, mean fusion and the label cluster
centred on the label. A float32 volume is compared with the reference run on the same float32
values.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _backends import SCHEDULED_BACKENDS, select_backend
from _reference import algorithm1, cluster_reference

from midas_loss import MidasTarget, find_modes

RNG = np.random.default_rng(21)

#: (D, pixels) per configuration: at least 2,000 pixels per dtype and back-end.
SIZES = [(48, 1000), (96, 700), (192, 400)]
DTYPES = [torch.float64, torch.float32]


def at_scale(test):
    """Every back-end (the device schedule too), both dtypes, every (D, pixels) of SIZES."""
    for mark in (
        pytest.mark.parametrize(("d", "n"), SIZES, ids=[f"D{d}" for d, _ in SIZES]),
        pytest.mark.parametrize("dtype", DTYPES, ids=["float64", "float32"]),
        pytest.mark.parametrize("backend", SCHEDULED_BACKENDS),
    ):
        test = mark(test)
    return test


def noisy_ensemble(m: int, d: int, n: int, dtype: torch.dtype) -> tuple[list[torch.Tensor], torch.Tensor]:
    """``m`` members (1, D, 1, n): a Laplacian surface near a shared disparity, a weaker second
    surface, and a noise floor whose bins are a few times eps (many one-bin tail modes), in
    ``dtype``; and the label (1, 1, n) near the surface."""
    bins = np.arange(d)[None, :, None]
    true = RNG.uniform(4, d - 4, (1, 1, n))
    label = true + RNG.normal(0, 0.7, (1, 1, n))
    members = []
    for _ in range(m):
        main = np.exp(-np.abs(bins - true - RNG.normal(0, 1.5, (1, 1, n))) / 1.2)
        second = np.exp(-np.abs(bins - RNG.uniform(0, d, (1, 1, n))) / 0.8)
        floor = RNG.uniform(0, 6.0 / d, (1, d, n)) * (RNG.uniform(size=(1, d, n)) < 0.6)
        p = main / main.sum(1, keepdims=True) + 0.3 * second / second.sum(1, keepdims=True) + floor
        p = p / p.sum(1, keepdims=True)
        members.append(torch.from_numpy(p[:, :, None, :]).to(dtype))
    return members, torch.from_numpy(label[:, 0][:, None, :]).to(dtype)


def reference_modes(p: np.ndarray, dtype: torch.dtype) -> list[tuple[float, float, float]]:
    """Algorithm 1 on one pixel, each (w, mu, b) rounded to the dtype find_modes returns."""
    modes = algorithm1(p)
    if dtype == torch.float32:
        return [tuple(float(np.float32(v)) for v in mode) for mode in modes]
    return modes


def compare_targets(members: list[torch.Tensor], label: torch.Tensor, out: torch.Tensor, tol: float) -> list[str]:
    """Pixels (1, 1, n) where ``out`` differs from the reference: cluster count, or any value
    beyond ``tol`` (relative to its magnitude, and at least ``tol`` absolute)."""
    d = members[0].shape[1]
    dtype = members[0].dtype
    bad = []
    for x in range(members[0].shape[3]):
        pts = [mode for m in members for mode in reference_modes(m[0, :, 0, x].numpy(), dtype)]
        want = np.array(cluster_reference(pts, float(label[0, 0, x]), d)).reshape(-1, 3)
        got = out[0, :, :, 0, x].double().numpy()
        k = len(want)
        if (got[k:, 0] != 0).any() or not np.allclose(got[:k], want, rtol=tol, atol=tol):
            bad.append(f"pixel {x}: {k} clusters expected {want.tolist()}, got {got[: max(k, 1)].tolist()}")
    return bad


@at_scale
def test_paper_preset_equals_reference_on_every_pixel(
    d: int, n: int, dtype: torch.dtype, backend: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    backend, dev = select_backend(backend, monkeypatch)
    members, label = noisy_ensemble(3, d, n, dtype)
    out = MidasTarget(backend=backend)([m.to(dev) for m in members], label.to(dev)).cpu()
    tol = 1e-5 if dtype == torch.float32 else 1e-9
    bad = compare_targets(members, label, out, tol)
    assert not bad, f"{len(bad)} of {n} pixels differ; first: {bad[:3]}"


@at_scale
def test_find_modes_equals_reference_and_one_bin_modes_sit_on_their_bins(
    d: int, n: int, dtype: torch.dtype, backend: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    backend, dev = select_backend(backend, monkeypatch)
    members, _ = noisy_ensemble(1, d, n, dtype)
    prob = members[0]
    out = find_modes(prob.to(dev), backend=backend).cpu().double().numpy()
    tol = 1e-5 if dtype == torch.float32 else 1e-9
    one_bin = 0
    for x in range(n):
        p = prob[0, :, 0, x].numpy()
        want = np.array(reference_modes(p, dtype)).reshape(-1, 3)
        got = out[0, :, :, 0, x]
        k = len(want)
        np.testing.assert_allclose(got[:k], want, rtol=tol, atol=tol, err_msg=f"pixel {x}")
        assert (got[k:] == [0.0, 0.0, 1.0]).all()
        # A mode whose mass lies in one bin (the reference's b is then exactly 0) is exactly
        # (p_m, m, 0): on its bin, with its bin's mass.
        for ref, mine in zip(want, got[:k], strict=True):
            if ref[2] == 0.0:
                one_bin += 1
                m = int(ref[1])
                assert ref.tolist() == [float(p[m]), float(m), 0.0]
                assert mine.tolist() == ref.tolist(), f"pixel {x}: {mine.tolist()} != {ref.tolist()}"
    assert one_bin >= n  # the ensembles do hold many one-bin modes


def _spikes(d: int, where: dict[int, float], dtype: torch.dtype) -> np.ndarray:
    p = np.zeros(d)
    for i, v in where.items():
        p[i] = v
    return p.astype(np.float64 if dtype == torch.float64 else np.float32)


# Constructed pixels: modes exactly one radius apart, chains through the label point, and
# symmetric dyadic modes (whose mu is exact in every summation order).
CONSTRUCTED = [
    # (member spikes per member, label)
    ([{20: 0.5, 23: 0.3}, {20: 0.4, 26: 0.2}, {29: 0.25}], 40.0),  # a chain 20-23-26-29 of gaps 3
    ([{10: 0.5}, {16: 0.5}, {30: 0.5}], 13.0),  # 10 - label 13 - 16: a chain through the label
    ([{10: 0.5}, {16: 0.5}, {30: 0.5}], 13.5),  # gaps 3.5 and 2.5: 10 is noise
    ([{10: 0.3, 14: 0.3}, {17: 0.3}, {30: 0.5, 33: 0.2}], 20.0),  # 14-17 (3) and 17-20 (3), 30-33 (3)
    ([{5: 0.125, 6: 0.25, 7: 0.125}, {9: 0.5}, {12: 0.5}], 44.0),  # a symmetric mode (mu 6) 3 from 9
    ([{5: 0.125, 6: 0.25, 7: 0.125}, {9: 0.5}, {12: 0.5}], 3.0),  # and the label 3 below it
]


@pytest.mark.parametrize("backend", SCHEDULED_BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float64", "float32"])
def test_constructed_ties_at_the_radius(dtype: torch.dtype, backend: str, monkeypatch: pytest.MonkeyPatch) -> None:
    backend, dev = select_backend(backend, monkeypatch)
    d = 48
    members = [
        torch.from_numpy(np.stack([_spikes(d, CONSTRUCTED[x][0][i], dtype) for x in range(len(CONSTRUCTED))], -1))
        .view(1, d, 1, len(CONSTRUCTED))
        for i in range(3)
    ]
    label = torch.tensor([[[lab for _, lab in CONSTRUCTED]]], dtype=dtype)
    out = MidasTarget(backend=backend)([m.to(dev) for m in members], label.to(dev)).cpu()
    assert not compare_targets(members, label, out, 1e-6)
    # The chains the reference forms, spelled out: slot 0 is the label cluster.
    counts = (out[0, :, 0, 0] > 0).sum(0).tolist()
    assert counts == [2, 1, 1, 2, 2, 1]
    np.testing.assert_allclose(out[0, 0, :, 0, 1].double().numpy(), [(0.5 + 1.0 + 0.5) / 3, 13.0, (0 + 0.8 + 0) / 3])
