"""Disparity estimators: from a probability volume (B, D, H, W) to a disparity map (B, H, W).

* :func:`soft_argmin` / :class:`SoftArgmin`: the expectation over all bins (the regression of
  PSMNet/GwcNet, differentiable).
* :func:`argmax_disparity` / :class:`ArgmaxDisparity`: the most probable bin.
* :func:`dme` / :class:`DME`: the dominant-modal estimator of ADL (Xu et al., CVPR 2024) that
  MIDAS uses at inference: the expectation over the dominant mode only, which is robust to
  multi-modal volumes.

All estimators read D from the tensor (bins d = 0..D-1, any D >= 1), follow the input's device,
compute in float32 for float16/bfloat16 input (float64 stays float64) and return the input's
dtype unless ``dtype`` asks for another. Disparities are in bins. bfloat16 holds integers
exactly only up to 256 (and float16 up to 2048), so for a large D and half-precision volumes
pass ``dtype=torch.float32`` to keep the estimate's resolution.

Validation of the volume's values (finite, non-negative; ``check_values=True``, the default)
never lets bad input through silently, and costs:

* on a CPU: one read of the volume and one host synchronisation, with a detailed message (how
  many NaN/inf entries, the minimum) when it fails;
* on the accelerator's schedule (CUDA, other devices, ``MIDAS_SCHEDULE=device``) and under
  ``torch.compile``: five operations and no synchronisation
  (:func:`midas_loss.core.checks.assert_volume_values`, ``torch._assert_async``). On CUDA a
  failure is a device-side assertion naming the argument, reported at the next
  synchronisation; it leaves the CUDA context unusable, so debug bad input on the CPU (or with
  ``prob.cpu()``) for the detailed message. CPU tensors under ``MIDAS_SCHEDULE=device`` raise
  the CPU's ``ValueError`` at once.

``check_values=False`` skips the check (no operation at all).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .core.checks import assert_volume_values, check_volume, check_volume_values
from .core.dtypes import compute_dtype
from .core.schedule import device_schedule
from .kernels.dme import dominant_modal_chunked

__all__ = ["DME", "ArgmaxDisparity", "SoftArgmin", "argmax_disparity", "dme", "soft_argmin"]


def _check_dtype(dtype: torch.dtype | None) -> None:
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise TypeError(f"dtype: expected None or a floating torch.dtype, got {dtype!r}")


def _checked(prob: Tensor, check_values: bool, dtype: torch.dtype | None) -> Tensor:
    """The validated volume (and ``dtype``) of an estimator call (see the module's notes on what
    ``check_values`` costs)."""
    prob = check_volume("prob", prob, check_values=False)
    _check_dtype(dtype)
    if check_values:
        if torch.compiler.is_compiling() or device_schedule(prob.device):
            assert_volume_values("prob", prob)
        else:
            check_volume_values("prob", prob)
    return prob


def soft_argmin(
    prob: Tensor, *, check_values: bool = True, dtype: torch.dtype | None = None
) -> Tensor:
    """Expectation of the bin index over all D bins, ``sum_d d * prob[:, d]``.

    The volume is used as given (not renormalised), as the regression heads of PSMNet and GwcNet
    do; a softmax output sums to 1 along D. Differentiable.

    Args:
        prob: Probability volume, non-negative.
        check_values: Check that ``prob`` is finite and non-negative (one host sync on a CPU,
            none on the accelerator's schedule: see the module's notes).
        dtype: Output dtype; default the dtype of ``prob``.

    Returns:
        Disparity in bins.

    Shape:
        - prob: (B, D, H, W)
        - output: (B, H, W)
    """
    prob = _checked(prob, check_values, dtype)
    b, d, h, w = prob.shape
    x = prob.to(compute_dtype(prob.dtype))
    ramp = torch.arange(d, dtype=x.dtype, device=x.device).view(1, 1, d)
    out = torch.matmul(ramp, x.reshape(b, d, h * w)).reshape(b, h, w)
    return out.to(dtype or prob.dtype)


def argmax_disparity(
    prob: Tensor, *, check_values: bool = True, dtype: torch.dtype | None = None
) -> Tensor:
    """The most probable bin (the first one on ties), as a floating disparity map.

    Not differentiable (the output has no gradient).

    Args:
        prob: Probability volume, non-negative.
        check_values: As in :func:`soft_argmin`.
        dtype: As in :func:`soft_argmin`.

    Returns:
        Disparity in bins (integer values).

    Shape:
        - prob: (B, D, H, W)
        - output: (B, H, W)
    """
    prob = _checked(prob, check_values, dtype)
    return prob.detach().argmax(1).to(dtype or prob.dtype)


def dme(prob: Tensor, *, check_values: bool = True, dtype: torch.dtype | None = None) -> Tensor:
    """Dominant-modal estimator (DME) of ADL (CVPR 2024), the estimator MIDAS uses at inference.

    Per pixel:

    1. Blur the volume along D with a width-5 box filter (zero padding, same size).
    2. On the blurred curve, with ``a`` its (first) argmax, the first mode spans ``[l, r]``:
       ``r`` is the last bin before the curve rises again (``D-1`` if it never does), ``l``
       the nearest bin at or left of ``a`` below which it rises again (``0`` if none). If the
       mode is lopsided, ``|2a - l - r| >= 3``, the window ``a ± min(r - a, a - l)`` is used.
    3. A second mode is found the same way on the blurred curve with the first window set to 0.
    4. The original probabilities inside the first window and those inside the second but not
       the first are compared by mass; the heavier one is kept (ties to the first),
       renormalised, and its expectation is returned.

    This agrees with the authors' ``dominant_modal_estimator`` (xxxupeng/ADL) on probability
    volumes, with three deliberate differences:

    * a pixel whose kept mode has no mass (an all-zero pixel) returns 0 instead of NaN (0/0);
    * the ends of the D axis always count as a rise (the release pads with the value 1, which
      is the same for any volume whose blurred values stay below 1, i.e. for every
      probability volume);
    * the blurred curve is summed left to right in float64 for every input dtype, so the
      windows are those of the rule in exact arithmetic, the same on every device. The
      release blurs in the input's dtype with ``conv1d``; in float32 its rounding decides the
      strict comparisons on (nearly) flat stretches, e.g. a constant floor added to a volume,
      and a few such pixels then get other windows.

    It reads D from the tensor instead of a fixed ``maxdisp``; D = 1 gives 0. The volume is
    processed in chunks of rows (a few MiB each on a CPU) so that the temporaries stay small.
    Differentiable with respect to ``prob`` (the windows are piecewise constant).

    Args:
        prob: Probability volume, non-negative (need not be normalised: the kept mode is).
        check_values: As in :func:`soft_argmin`.
        dtype: As in :func:`soft_argmin`.

    Returns:
        Disparity in bins (the dominant mode's expectation).

    Shape:
        - prob: (B, D, H, W)
        - output: (B, H, W)
    """
    prob = _checked(prob, check_values, dtype)
    b, d, h, w = prob.shape
    ct = compute_dtype(prob.dtype)
    if d == 1:  # shape-based: a single bin is its own mode, at disparity 0
        out = (prob[:, 0].to(ct) * 0).reshape(b, h, w)
    else:
        out = dominant_modal_chunked(prob, ct)
    return out.to(dtype or prob.dtype)


class _Estimator(nn.Module):
    """Module form of an estimator function: holds its ``check_values`` and ``dtype``.

    Args:
        check_values: Check that the volume is finite and non-negative (see the module's
            notes for the cost on each schedule).
        dtype: Output dtype; default the volume's dtype.

    Shape:
        - input: (B, D, H, W)
        - output: (B, H, W)
    """

    def __init__(self, *, check_values: bool = True, dtype: torch.dtype | None = None) -> None:
        super().__init__()
        _check_dtype(dtype)
        self.check_values = check_values
        self.dtype = dtype

    def _estimate(self, prob: Tensor, *, check_values: bool, dtype: torch.dtype | None) -> Tensor:
        raise NotImplementedError  # pragma: no cover - each subclass names its function

    def forward(self, prob: Tensor) -> Tensor:
        return self._estimate(prob, check_values=self.check_values, dtype=self.dtype)


class SoftArgmin(_Estimator):
    """Module form of :func:`soft_argmin`: ``check_values`` and ``dtype`` as there,
    (B, D, H, W) -> (B, H, W)."""

    _estimate = staticmethod(soft_argmin)


class ArgmaxDisparity(_Estimator):
    """Module form of :func:`argmax_disparity`: ``check_values`` and ``dtype`` as there,
    (B, D, H, W) -> (B, H, W)."""

    _estimate = staticmethod(argmax_disparity)


class DME(_Estimator):
    """Module form of :func:`dme`, the dominant-modal estimator of ADL (CVPR 2024):
    ``check_values`` and ``dtype`` as there, (B, D, H, W) -> (B, H, W)."""

    _estimate = staticmethod(dme)
