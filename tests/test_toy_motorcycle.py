"""Tests of the Motorcycle loader and the half-resolution rule (midas_loss.toy.motorcycle)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from midas_loss.toy.motorcycle import halve_stereo_pair, load_motorcycle


def _ref_halve_disp(disp: np.ndarray, max_spread: float | None) -> np.ndarray:
    h2, w2 = disp.shape[0] // 2, disp.shape[1] // 2
    out = np.full((h2, w2), np.inf)
    for i in range(h2):
        for j in range(w2):
            block = disp[2 * i : 2 * i + 2, 2 * j : 2 * j + 2].ravel()
            if not np.isfinite(block).all():
                continue
            if max_spread is not None and block.max() - block.min() > max_spread:
                continue
            out[i, j] = block.mean() / 2
    return out


@pytest.mark.parametrize("max_spread", [1.0, None, 0.0])
def test_halve_matches_reference(max_spread: float | None) -> None:
    rng = np.random.default_rng(0)
    disp = rng.uniform(3, 9, size=(7, 9))
    disp[0, 0] = np.inf
    disp[3, 4] = np.nan
    disp[5, 2] += 5  # a depth edge
    left = torch.from_numpy(rng.random((3, 7, 9)))
    right = torch.from_numpy(rng.random((3, 7, 9)))
    out = halve_stereo_pair(left, right, torch.from_numpy(disp), max_spread=max_spread)
    assert out.left.shape == out.right.shape == (3, 3, 4)
    assert out.disparity.shape == (3, 4) and out.disparity.dtype == torch.float64
    np.testing.assert_allclose(out.disparity.numpy(), _ref_halve_disp(disp, max_spread), rtol=1e-12)
    np.testing.assert_allclose(
        out.left[1, 2, 3].item(), left[1, 4:6, 6:8].mean().item(), rtol=1e-12
    )
    assert torch.isposinf(out.disparity[0, 0])


def test_halve_validation() -> None:
    img = torch.rand(3, 4, 4)
    with pytest.raises(ValueError, match=r"disparity: expected the images' size \(H, W\) = \(4, 4\)"):
        halve_stereo_pair(img, img, torch.rand(4, 5))
    with pytest.raises(ValueError, match="right: expected the shape of left"):
        halve_stereo_pair(img, torch.rand(3, 4, 6), torch.rand(4, 4))
    with pytest.raises(ValueError, match="max_spread: expected a value >= 0"):
        halve_stereo_pair(img, img, torch.rand(4, 4), max_spread=-1.0)
    with pytest.raises(ValueError, match="left: expected at least 2x2 pixels"):
        halve_stereo_pair(torch.rand(3, 1, 4), torch.rand(3, 1, 4), torch.rand(1, 4))
    with pytest.raises(ValueError, match="resolution: expected one of 'full', 'half', 'quarter'"):
        load_motorcycle("eighth")  # type: ignore[arg-type]


def test_missing_skimage_message(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    with pytest.raises(ImportError, match=r"midas-loss\[demo\]"):
        load_motorcycle()


def _warp_error(pair, sign: float) -> float:
    """Mean |left - right(x + sign * d)| over valid pixels (bilinear lookup along rows)."""
    left, right, disp = pair
    h, w = disp.shape
    valid = torch.isfinite(disp)
    xs = torch.arange(w, dtype=torch.float32).expand(h, w)
    xr = xs + sign * torch.where(valid, disp, torch.zeros_like(disp))
    ok = valid & (xr >= 0) & (xr <= w - 1)
    x0 = xr.floor().long().clamp(0, w - 2)
    f = xr - x0
    rows = torch.arange(h)[:, None].expand(h, w)
    sample = right[:, rows, x0] * (1 - f) + right[:, rows, x0 + 1] * f
    return float((sample - left).abs().mean(0)[ok].mean())


def test_motorcycle_full_and_half() -> None:
    pytest.importorskip("skimage")
    full = load_motorcycle()
    assert full.left.shape == full.right.shape == (3, 500, 741)
    assert full.disparity.shape == (500, 741)
    assert full.left.dtype == full.disparity.dtype == torch.float32
    assert 0 <= full.left.min() and full.left.max() <= 1
    d = full.disparity
    invalid = ~torch.isfinite(d)
    assert invalid.any() and torch.isposinf(d[invalid]).all()  # invalid = +inf
    assert 7.0 <= d[~invalid].min() and d[~invalid].max() <= 60.0
    # x_right = x_left - d: the photometric error is far lower with -d than with +d
    assert _warp_error(full, -1.0) < 0.5 * _warp_error(full, +1.0)

    half = load_motorcycle("half")
    assert half.left.shape == (3, 250, 370) and half.disparity.shape == (250, 370)
    hd = half.disparity
    hv = torch.isfinite(hd)
    assert 0.8 < hv.float().mean() < 0.9
    assert 3.5 <= hd[hv].min() and hd[hv].max() <= 30.0
    # halved disparity aligns the half-res views as well as the full-res ones
    assert _warp_error(half, -1.0) < 0.5 * _warp_error(half, +1.0)
    np.testing.assert_allclose(
        hd.numpy(), _ref_halve_disp(d.numpy().astype(np.float64), 1.0).astype(np.float32), rtol=1e-6
    )
