"""Tests of the stereo metrics against hand-computed values and a plain numpy reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from midas_loss.metrics import (
    D1,
    EPE,
    BadPixelRate,
    StereoMetrics,
    bad_pixel_rate,
    d1,
    epe,
    valid_pixels,
)

NAN, INF = float("nan"), float("inf")


def batch() -> tuple[torch.Tensor, torch.Tensor]:
    """Two 1x4 images; the comments give |error| at the valid pixels.

    image 0: valid gt 1.5 (err 0.5), 6 (err 4); gt 0 and NaN are invalid.
    image 1: valid gt 80 (err 3.5, < 5 % of 80), 40 (err 10), 7.5 (err 0.5); gt inf invalid.
    """
    pred = torch.tensor([[[1.0, 2.0, 10.0, 4.0]], [[83.5, 50.0, 7.0, 3.0]]])
    disp = torch.tensor([[[1.5, 0.0, 6.0, NAN]], [[80.0, 40.0, 7.5, INF]]])
    return pred, disp


def test_valid_pixels() -> None:
    _pred, disp = batch()
    expected = torch.tensor([[[True, False, True, False]], [[True, True, True, False]]])
    assert torch.equal(valid_pixels(disp), expected)
    expected_max = expected.clone()
    expected_max[1, 0, 0] = False  # 80 >= 50
    assert torch.equal(valid_pixels(disp, max_disp=50), expected_max)
    assert torch.equal(valid_pixels(disp, max_disp=80), expected_max)  # exclusive bound
    mask = torch.ones(2, 1, 4, dtype=torch.bool)
    mask[0, 0, 0] = False
    assert torch.equal(valid_pixels(disp, mask), expected & mask)


def test_epe_hand_computed() -> None:
    pred, disp = batch()
    assert epe(pred, disp).item() == pytest.approx(18.5 / 5)
    torch.testing.assert_close(epe(pred, disp, reduction="none"), torch.tensor([2.25, 14 / 3]))
    assert epe(pred, disp, reduction="images").item() == pytest.approx((2.25 + 14 / 3) / 2)
    assert epe(pred, disp, max_disp=50).item() == pytest.approx(15 / 4)
    mask = torch.ones(2, 1, 4, dtype=torch.bool)
    mask[0, 0, 2] = False  # drop the err-4 pixel
    assert epe(pred, disp, mask).item() == pytest.approx(14.5 / 4)


def test_bad_pixel_rate_hand_computed() -> None:
    pred, disp = batch()
    assert bad_pixel_rate(pred, disp, 3).item() == pytest.approx(60.0)  # 4, 3.5, 10 of 5
    assert bad_pixel_rate(pred, disp, 0.5).item() == pytest.approx(60.0)  # strict: 0.5 is good
    assert bad_pixel_rate(pred, disp, 0.4).item() == pytest.approx(100.0)
    assert bad_pixel_rate(pred, disp, 10).item() == 0.0
    torch.testing.assert_close(
        bad_pixel_rate(pred, disp, 3, reduction="none"), torch.tensor([50.0, 200 / 3])
    )
    assert bad_pixel_rate(pred, disp, 3, reduction="images").item() == pytest.approx(
        (50 + 200 / 3) / 2
    )


def test_d1_hand_computed() -> None:
    pred, disp = batch()
    # Outliers: err 4 at gt 6 (> 0.3) and err 10 at gt 40 (> 2); err 3.5 at gt 80 is < 4.
    assert d1(pred, disp).item() == pytest.approx(40.0)
    torch.testing.assert_close(d1(pred, disp, reduction="none"), torch.tensor([50.0, 100 / 3]))
    assert d1(pred, disp, reduction="images").item() == pytest.approx((50 + 100 / 3) / 2)
    # Exactly 3 px or exactly 5 % is not an outlier.
    gt = torch.tensor([[[100.0, 40.0]]])
    assert d1(gt + torch.tensor([[[5.0, 3.0]]]), gt).item() == 0.0
    assert d1(gt + torch.tensor([[[5.001, 3.001]]]), gt).item() == pytest.approx(100.0)


def test_empty_valid_set_is_nan() -> None:
    pred = torch.ones(2, 3, 3)
    disp = torch.full((2, 3, 3), NAN)
    disp[1] = 0.0
    for reduction in ("pixels", "images"):
        assert math.isnan(epe(pred, disp, reduction=reduction).item())
        assert math.isnan(bad_pixel_rate(pred, disp, 1, reduction=reduction).item())
        assert math.isnan(d1(pred, disp, reduction=reduction).item())
    assert bool(torch.isnan(epe(pred, disp, reduction="none")).all())
    mask = torch.zeros(2, 3, 3, dtype=torch.bool)
    assert math.isnan(epe(pred, torch.ones(2, 3, 3), mask).item())
    # One empty image: NaN for that image, skipped by "images".
    disp[0] = 2.0
    torch.testing.assert_close(
        epe(pred, disp, reduction="none"), torch.tensor([1.0, NAN]), equal_nan=True
    )
    assert epe(pred, disp, reduction="images").item() == 1.0


def test_non_finite_predictions() -> None:
    pred, disp = batch()
    pred[0, 0, 1] = NAN  # at an invalid pixel: ignored
    pred[1, 0, 3] = INF
    assert epe(pred, disp).item() == pytest.approx(3.7)
    pred[0, 0, 0] = NAN  # at a valid pixel: EPE is NaN, and the pixel counts as bad
    assert math.isnan(epe(pred, disp).item())
    assert bad_pixel_rate(pred, disp, 100).item() == pytest.approx(20.0)
    assert d1(pred, disp).item() == pytest.approx(60.0)


def _ref_metrics(pred: np.ndarray, disp: np.ndarray, thresholds, max_disp):
    """Per-pixel loops: (epe, bad rates, d1) over all valid pixels."""
    errs, bads, outliers = [], [[] for _ in thresholds], []
    for p, g in zip(pred.ravel(), disp.ravel(), strict=True):
        if not (np.isfinite(g) and g > 0) or (max_disp is not None and not g < max_disp):
            continue
        e = abs(float(p) - float(g))
        errs.append(e)
        for i, t in enumerate(thresholds):
            bads[i].append(100.0 if e > t else 0.0)
        outliers.append(100.0 if (e > 3 and e > 0.05 * g) else 0.0)
    if not errs:
        return math.nan, [math.nan] * len(thresholds), math.nan
    return float(np.mean(errs)), [float(np.mean(b)) for b in bads], float(np.mean(outliers))


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    max_disp=st.one_of(st.none(), st.floats(1.0, 60.0)),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_property_matches_reference(seed: int, max_disp, dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(seed)
    disp = torch.rand(2, 3, 5, generator=g, dtype=torch.float64) * 60 - 5
    disp[torch.rand(disp.shape, generator=g) < 0.1] = NAN
    pred = disp.nan_to_num(20.0) + torch.randn(disp.shape, generator=g, dtype=torch.float64) * 4
    pred, disp = pred.to(dtype), disp.to(dtype)
    thresholds = (0.5, 1.0, 3.0)
    ref_epe, ref_bad, ref_d1 = _ref_metrics(pred.numpy(), disp.numpy(), thresholds, max_disp)
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    np.testing.assert_allclose(epe(pred, disp, max_disp=max_disp).item(), ref_epe, rtol=tol)
    for t, ref in zip(thresholds, ref_bad, strict=True):
        got = bad_pixel_rate(pred, disp, t, max_disp=max_disp).item()
        np.testing.assert_allclose(got, ref, rtol=tol)
    np.testing.assert_allclose(d1(pred, disp, max_disp=max_disp).item(), ref_d1, rtol=tol)
    metrics = StereoMetrics(thresholds, max_disp=max_disp)
    metrics.update(pred[:1], disp[:1])
    metrics.update(pred[1:], disp[1:])
    out = metrics.compute()
    np.testing.assert_allclose(out["epe"].item(), ref_epe, rtol=tol)
    np.testing.assert_allclose(out["d1"].item(), ref_d1, rtol=tol)
    np.testing.assert_allclose(out["bad_0.5"].item(), ref_bad[0], rtol=tol)


def test_stereo_metrics_accumulates() -> None:
    pred, disp = batch()
    metrics = StereoMetrics((0.5, 3))
    assert metrics.keys() == ["epe", "bad_0.5", "bad_3", "d1"]
    assert all(math.isnan(v.item()) for v in metrics.compute().values())
    metrics.update(pred[:1], disp[:1])
    metrics.update(pred[1:], disp[1:])
    out = metrics.compute()
    assert out["epe"].item() == pytest.approx(epe(pred, disp).item())
    assert out["bad_3"].item() == pytest.approx(60.0)
    assert out["d1"].item() == pytest.approx(40.0)
    per_image = StereoMetrics((3,), average="images")
    per_image.update(pred, disp)
    per_image.update(pred[:1], torch.full((1, 1, 4), NAN))  # no valid pixel: not counted
    out = per_image.compute()
    assert out["epe"].item() == pytest.approx((2.25 + 14 / 3) / 2)
    assert out["d1"].item() == pytest.approx((50 + 100 / 3) / 2)
    metrics.reset()
    assert math.isnan(metrics.compute()["epe"].item())


def test_half_precision_inputs() -> None:
    pred, disp = batch()
    for dtype in (torch.float16, torch.bfloat16):
        out = epe(pred.to(dtype), disp.to(dtype))
        assert out.dtype == torch.float32
        assert out.item() == pytest.approx(3.7, abs=0.05)
    assert epe(pred.double(), disp).dtype == torch.float64


def test_modules_agree_with_functions() -> None:
    pred, disp = batch()
    mask = torch.rand(2, 1, 4) > 0.3
    for reduction in ("pixels", "images", "none"):
        kw = {"max_disp": 60.0, "reduction": reduction}
        torch.testing.assert_close(
            EPE(**kw)(pred, disp, mask), epe(pred, disp, mask, **kw), equal_nan=True
        )
        torch.testing.assert_close(
            BadPixelRate(1.0, **kw)(pred, disp, mask),
            bad_pixel_rate(pred, disp, 1.0, mask, **kw),
            equal_nan=True,
        )
        torch.testing.assert_close(
            D1(**kw)(pred, disp, mask), d1(pred, disp, mask, **kw), equal_nan=True
        )


def test_input_errors() -> None:
    pred, disp = batch()
    with pytest.raises(
        ValueError, match=r"pred: expected a 3-D tensor \(B, H, W\), got shape \(2, 4\)"
    ):
        epe(pred[:, 0], disp)
    with pytest.raises(
        ValueError, match=r"pred: expected shape \(B, H, W\) = \(2, 1, 4\), got \(1, 1, 4\)"
    ):
        epe(pred[:1], disp)
    with pytest.raises(
        ValueError, match=r"disp: expected a 3-D tensor \(B, H, W\), got shape \(2, 4\)"
    ):
        epe(pred, disp[:, 0])
    with pytest.raises(TypeError, match=r"pred: expected a floating-point tensor.*int64"):
        epe(pred.long(), disp)
    with pytest.raises(
        TypeError, match=r"valid_mask: expected a torch.bool tensor, got dtype torch.float32"
    ):
        epe(pred, disp, torch.ones(2, 1, 4))
    with pytest.raises(
        ValueError, match=r"valid_mask: expected shape \(B, H, W\) = \(2, 1, 4\), got \(2, 4\)"
    ):
        epe(pred, disp, torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"threshold: expected a value >= 0.0, got -1"):
        bad_pixel_rate(pred, disp, -1)
    with pytest.raises(TypeError, match=r"threshold: expected a real number, got str"):
        bad_pixel_rate(pred, disp, "3")
    with pytest.raises(ValueError, match=r"max_disp: expected a value > 0.0, got 0"):
        d1(pred, disp, max_disp=0)
    with pytest.raises(
        ValueError, match=r"reduction: expected one of 'pixels', 'images', 'none', got 'sum'"
    ):
        epe(pred, disp, reduction="sum")
    with pytest.raises(
        ValueError, match=r"average: expected one of 'pixels', 'images', got 'none'"
    ):
        StereoMetrics(average="none")
    with pytest.raises(ValueError, match=r"thresholds: expected distinct values"):
        StereoMetrics((1, 1.0))
    with pytest.raises(TypeError, match=r"thresholds: expected a sequence of numbers, got float"):
        StereoMetrics(3.0)
    with pytest.raises(ValueError, match=r"threshold: expected a value >= 0.0"):
        BadPixelRate(-0.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.cuda
def test_cuda_matches_cpu() -> None:
    pred, disp = batch()
    torch.testing.assert_close(epe(pred.cuda(), disp.cuda()).cpu(), epe(pred, disp))
    metrics = StereoMetrics()
    metrics.update(pred.cuda(), disp.cuda())
    out = metrics.compute()
    assert out["d1"].device.type == "cuda"
    assert out["d1"].item() == pytest.approx(40.0)
