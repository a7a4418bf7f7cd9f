"""Stereo metrics: end-point error, bad-pixel rates and KITTI's D1.

Every metric compares a predicted disparity ``pred`` (B, H, W) with the ground truth ``disp``
(B, H, W) on the *valid* pixels only (:func:`valid_pixels`): ``disp`` finite and > 0, below
``max_disp`` when given, and ``valid_mask`` true when given. The paper reports bad-pixel rates
with a threshold of 3 px on KITTI, 2 px on Middlebury (half resolution) and 1 px on ETH3D.

Reductions (``reduction``):

* ``"pixels"`` (default): one value over all valid pixels of the batch.
* ``"images"``: the mean of the per-image values over the images that have valid pixels (the
  KITTI protocol averages per image).
* ``"none"``: the per-image values, shape (B,).

An empty valid set gives NaN (an image with no valid pixel gives NaN under ``"none"`` and is
skipped under ``"images"``); nothing is ever divided by zero. A non-finite prediction at a
valid pixel counts as a bad pixel for every threshold (and makes the EPE non-finite), so that a
broken network cannot look good. Rates are percentages (0..100). Results are float32, or
float64 when an input is float64; no host synchronisation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal, get_args

import torch
from torch import Tensor, nn

from .core.checks import (
    check_choice,
    check_disparity,
    check_floating,
    check_mask,
    check_number,
    check_rank,
    check_same_device,
)
from .core.dtypes import compute_dtype
from .core.masks import valid_disparity

__all__ = [
    "D1",
    "EPE",
    "REDUCTIONS",
    "BadPixelRate",
    "Reduction",
    "StereoMetrics",
    "bad_pixel_rate",
    "d1",
    "epe",
    "valid_pixels",
]

Reduction = Literal["pixels", "images", "none"]
REDUCTIONS: tuple[str, ...] = get_args(Reduction)

# KITTI 2015 outlier rule: error > 3 px and > 5 % of the true disparity.
_D1_PIXELS = 3.0
_D1_RELATIVE = 0.05


def _check_max_disp(max_disp: float | None) -> float | None:
    if max_disp is None:
        return None
    return float(check_number("max_disp", max_disp, minimum=0.0, strict_min=True))


def valid_pixels(
    disp: Tensor, valid_mask: Tensor | None = None, *, max_disp: float | None = None
) -> Tensor:
    """The pixels a metric is evaluated on.

    A pixel is valid when ``disp`` is finite and ``disp > 0``, ``disp < max_disp`` when
    ``max_disp`` is given, and ``valid_mask`` is true when it is given.

    Args:
        disp: Ground-truth disparity (NaN/inf/0 mark missing ground truth).
        valid_mask: Optional boolean mask of pixels to evaluate.
        max_disp: Optional exclusive upper bound on ``disp``.

    Returns:
        Boolean mask.

    Shape:
        - disp: (B, H, W)
        - valid_mask: (B, H, W)
        - output: (B, H, W)
    """
    disp = check_rank("disp", check_floating("disp", disp), 3, "(B, H, W)")
    max_disp = _check_max_disp(max_disp)
    return _valid(disp, valid_mask, max_disp)


def _valid(disp: Tensor, valid_mask: Tensor | None, max_disp: float | None) -> Tensor:
    valid = valid_disparity(disp, max_disp)
    if valid_mask is not None:
        check_mask("valid_mask", valid_mask, *disp.shape)
        check_same_device(("disp", "valid_mask"), (disp, valid_mask))
        valid &= valid_mask
    return valid


def _prepare(
    pred: Tensor, disp: Tensor, valid_mask: Tensor | None, max_disp: float | None
) -> tuple[Tensor, Tensor, Tensor]:
    """Validated (abs error, ground truth, valid mask), in float32 or float64."""
    disp = check_rank("disp", check_floating("disp", disp), 3, "(B, H, W)")
    pred = check_disparity("pred", pred, *disp.shape)
    check_same_device(("pred", "disp"), (pred, disp))
    max_disp = _check_max_disp(max_disp)
    valid = _valid(disp, valid_mask, max_disp)
    ct = compute_dtype(pred.dtype, disp.dtype)
    gt = disp.to(ct)
    err = (pred.to(ct) - gt).abs()
    return err, gt, valid


def _bad_percent(err: Tensor, threshold: float) -> Tensor:
    """100 where the error exceeds ``threshold`` (NaN errors count as bad), else 0."""
    return (~(err <= threshold)).to(err.dtype) * 100


def _d1_percent(err: Tensor, gt: Tensor) -> Tensor:
    """100 where KITTI's outlier rule holds (error > 3 px and > 5 % of ``gt``), else 0."""
    outlier = ~((err <= _D1_PIXELS) | (err <= _D1_RELATIVE * gt.abs()))
    return outlier.to(err.dtype) * 100


def _image_sums(per_pixel: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Per-image sums of ``per_pixel`` over the valid pixels, and the valid-pixel counts.

    ``torch.where``, not a product: a non-finite value at an invalid pixel must not leak in.

    Shape:
        - per_pixel: (..., B, H, W)
        - valid: (B, H, W)
        - output: sums (..., B) in the dtype of ``per_pixel``, counts (B,) int64
    """
    zero = torch.zeros((), dtype=per_pixel.dtype, device=per_pixel.device)
    return torch.where(valid, per_pixel, zero).sum((-2, -1)), valid.sum((1, 2))


def _reduce(per_pixel: Tensor, valid: Tensor, reduction: str) -> Tensor:
    """Mean of ``per_pixel`` over valid pixels, per ``reduction``; NaN for empty sets."""
    sums, counts = _image_sums(per_pixel, valid)
    counts = counts.to(per_pixel.dtype)
    nan = torch.full((), math.nan, dtype=per_pixel.dtype, device=per_pixel.device)
    if reduction == "pixels":
        total = counts.sum()
        return torch.where(total > 0, sums.sum() / total.clamp_min(1), nan)
    per_image = torch.where(counts > 0, sums / counts.clamp_min(1), nan)
    if reduction == "none":
        return per_image
    has = counts > 0
    images = has.sum().to(per_pixel.dtype)
    mean = torch.where(has, per_image, 0).sum() / images.clamp_min(1)
    return torch.where(images > 0, mean, nan)


def epe(
    pred: Tensor,
    disp: Tensor,
    valid_mask: Tensor | None = None,
    *,
    max_disp: float | None = None,
    reduction: Reduction = "pixels",
) -> Tensor:
    """End-point error: mean absolute disparity error over the valid pixels, in pixels.

    Args:
        pred: Predicted disparity.
        disp: Ground-truth disparity; invalid where not finite or <= 0.
        valid_mask: Optional boolean mask of pixels to evaluate.
        max_disp: Optional exclusive upper bound on ``disp`` for a pixel to count.
        reduction: ``"pixels"``, ``"images"`` or ``"none"`` (see the module docstring).

    Returns:
        The EPE; NaN when there is no valid pixel.

    Shape:
        - pred, disp, valid_mask: (B, H, W)
        - output: () or (B,) for ``reduction="none"``
    """
    return _evaluate(pred, disp, valid_mask, max_disp, reduction, lambda err, _gt: err)


def _evaluate(
    pred: Tensor,
    disp: Tensor,
    valid_mask: Tensor | None,
    max_disp: float | None,
    reduction: Reduction,
    per_pixel: Callable[[Tensor, Tensor], Tensor],
) -> Tensor:
    """Every metric function's one rule: the reduction checked, the valid pixels chosen, the
    per-pixel score ``per_pixel(abs error, ground truth)`` reduced over them."""
    check_choice("reduction", reduction, REDUCTIONS)
    err, gt, valid = _prepare(pred, disp, valid_mask, max_disp)
    return _reduce(per_pixel(err, gt), valid, reduction)


def bad_pixel_rate(
    pred: Tensor,
    disp: Tensor,
    threshold: float,
    valid_mask: Tensor | None = None,
    *,
    max_disp: float | None = None,
    reduction: Reduction = "pixels",
) -> Tensor:
    """Percentage of valid pixels whose absolute error exceeds ``threshold`` (strictly).

    Args:
        pred: Predicted disparity, as in :func:`epe`.
        disp: Ground truth, as in :func:`epe`.
        threshold: Error threshold in pixels, >= 0 (3 for KITTI, 2 for Middlebury half
            resolution, 1 for ETH3D in the paper).
        valid_mask: As in :func:`epe`.
        max_disp: As in :func:`epe`.
        reduction: As in :func:`epe`.

    Returns:
        The rate in percent; NaN when there is no valid pixel.

    Shape:
        - pred, disp, valid_mask: (B, H, W)
        - output: () or (B,) for ``reduction="none"``
    """
    threshold = float(check_number("threshold", threshold, minimum=0.0))
    return _evaluate(pred, disp, valid_mask, max_disp, reduction, lambda err, _gt: _bad_percent(err, threshold))


def d1(
    pred: Tensor,
    disp: Tensor,
    valid_mask: Tensor | None = None,
    *,
    max_disp: float | None = None,
    reduction: Reduction = "pixels",
) -> Tensor:
    """KITTI's D1: percentage of valid pixels with error > 3 px *and* > 5 % of ``disp``.

    Args:
        pred: As in :func:`epe`.
        disp: As in :func:`epe`.
        valid_mask: As in :func:`epe`.
        max_disp: As in :func:`epe`.
        reduction: ``"pixels"``, ``"images"`` (the KITTI protocol) or ``"none"``.

    Returns:
        The D1 rate in percent; NaN when there is no valid pixel.

    Shape:
        - pred, disp, valid_mask: (B, H, W)
        - output: () or (B,) for ``reduction="none"``
    """
    return _evaluate(pred, disp, valid_mask, max_disp, reduction, _d1_percent)


class _Metric(nn.Module):
    """Module form of a metric function: holds ``max_disp`` and ``reduction``.

    Args:
        max_disp: Optional exclusive upper bound on the ground truth for a pixel to count.
        reduction: ``"pixels"``, ``"images"`` or ``"none"``.

    Shape:
        - pred, disp, valid_mask: (B, H, W)
        - output: () or (B,)
    """

    def __init__(self, *, max_disp: float | None = None, reduction: Reduction = "pixels") -> None:
        super().__init__()
        self.max_disp = _check_max_disp(max_disp)
        self.reduction = check_choice("reduction", reduction, REDUCTIONS)

    def _metric(self, pred: Tensor, disp: Tensor, valid_mask: Tensor | None, **kw: Any) -> Tensor:
        raise NotImplementedError  # pragma: no cover - each subclass names its function

    def forward(self, pred: Tensor, disp: Tensor, valid_mask: Tensor | None = None) -> Tensor:
        return self._metric(pred, disp, valid_mask, max_disp=self.max_disp, reduction=self.reduction)


class EPE(_Metric):
    """Module form of :func:`epe`: ``max_disp`` and ``reduction`` as there,
    (B, H, W) -> () or (B,)."""

    _metric = staticmethod(epe)


class BadPixelRate(_Metric):
    """Module form of :func:`bad_pixel_rate`: ``threshold`` (>= 0, in pixels), ``max_disp`` and
    ``reduction`` as there, (B, H, W) -> () or (B,)."""

    def __init__(
        self, threshold: float, *, max_disp: float | None = None, reduction: Reduction = "pixels"
    ) -> None:
        super().__init__(max_disp=max_disp, reduction=reduction)
        self.threshold = float(check_number("threshold", threshold, minimum=0.0))

    def _metric(self, pred: Tensor, disp: Tensor, valid_mask: Tensor | None, **kw: Any) -> Tensor:
        return bad_pixel_rate(pred, disp, self.threshold, valid_mask, **kw)


class D1(_Metric):
    """Module form of :func:`d1`: ``max_disp`` and ``reduction`` as there,
    (B, H, W) -> () or (B,)."""

    _metric = staticmethod(d1)


class StereoMetrics:
    """Accumulates EPE, bad-pixel rates and D1 over batches (torchmetrics-like).

    ``update`` adds a batch without synchronising with the device; ``compute`` returns a dict
    of 0-d tensors: ``"epe"``, ``"bad_<t>"`` per threshold ``t`` (formatted with ``:g``, e.g.
    ``"bad_3"``, ``"bad_0.5"``) and ``"d1"``, each NaN while no valid pixel has been seen.
    With ``average="pixels"`` every valid pixel of the data set weighs the same; with
    ``average="images"`` every image with valid pixels weighs the same (the KITTI protocol).
    Sums are kept in float64 (float32 on devices without float64) on the device of the first
    batch.

    Args:
        thresholds: Bad-pixel thresholds in pixels, each >= 0, distinct.
        max_disp: Optional exclusive upper bound on the ground truth for a pixel to count.
        average: ``"pixels"`` or ``"images"``.

    Shape:
        - update(pred, disp, valid_mask): (B, H, W) each
    """

    def __init__(
        self,
        thresholds: Sequence[float] = (1.0, 2.0, 3.0),
        *,
        max_disp: float | None = None,
        average: Literal["pixels", "images"] = "pixels",
    ) -> None:
        if isinstance(thresholds, (str, bytes)) or not isinstance(thresholds, Sequence):
            raise TypeError(
                f"thresholds: expected a sequence of numbers, got {type(thresholds).__name__}"
            )
        self.thresholds = tuple(
            float(check_number(f"thresholds[{i}]", t, minimum=0.0))
            for i, t in enumerate(thresholds)
        )
        if len(set(self.thresholds)) != len(self.thresholds):
            raise ValueError(f"thresholds: expected distinct values, got {self.thresholds}")
        self.max_disp = _check_max_disp(max_disp)
        self.average = check_choice("average", average, ("pixels", "images"))
        self.reset()

    def keys(self) -> list[str]:
        """The names ``compute`` returns, in order."""
        return ["epe", *(f"bad_{t:g}" for t in self.thresholds), "d1"]

    def reset(self) -> None:
        """Forget every batch seen so far."""
        self._sums: Tensor | None = None  # (2 + T,) per metric: pixel-weighted sums
        self._image_sums: Tensor | None = None  # (2 + T,) per metric: sums of per-image means
        self._pixels: Tensor | None = None  # () valid pixels
        self._images: Tensor | None = None  # () images with valid pixels

    def update(self, pred: Tensor, disp: Tensor, valid_mask: Tensor | None = None) -> None:
        """Add one batch.

        Args:
            pred: Predicted disparity.
            disp: Ground-truth disparity; invalid where not finite or <= 0.
            valid_mask: Optional boolean mask of pixels to evaluate.
        """
        err, gt, valid = _prepare(pred, disp, valid_mask, self.max_disp)
        per_pixel = [err, *(_bad_percent(err, t) for t in self.thresholds), _d1_percent(err, gt)]
        sums, counts = _image_sums(torch.stack(per_pixel), valid)  # (M, B), (B,)
        acc = torch.float32 if err.device.type == "mps" else torch.float64
        sums = sums.to(acc)
        has = counts > 0
        per_image = torch.where(has, sums / counts.clamp_min(1).to(acc), 0)
        if self._sums is None:
            self._sums = torch.zeros(len(per_pixel), dtype=acc, device=err.device)
            self._image_sums = torch.zeros_like(self._sums)
            self._pixels = torch.zeros((), dtype=torch.int64, device=err.device)
            self._images = torch.zeros((), dtype=torch.int64, device=err.device)
        check_same_device(("pred", "accumulated state"), (err, self._sums))
        self._sums += sums.sum(1)
        self._image_sums += per_image.sum(1)
        self._pixels += counts.sum()
        self._images += has.sum()

    def compute(self) -> dict[str, Tensor]:
        """The metrics over every batch since the last ``reset``; NaN where nothing was valid.

        Returns:
            ``{"epe": ..., "bad_<t>": ..., "d1": ...}``, 0-d tensors.
        """
        keys = self.keys()
        if self._sums is None:
            nan = torch.tensor(math.nan, dtype=torch.float64)
            return {k: nan.clone() for k in keys}
        if self.average == "pixels":
            sums, count = self._sums, self._pixels
        else:
            sums, count = self._image_sums, self._images
        values = torch.where(
            count > 0, sums / count.clamp_min(1).to(sums.dtype), torch.full_like(sums, math.nan)
        )
        return dict(zip(keys, values.unbind(0), strict=True))
