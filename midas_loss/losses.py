"""Training losses: MIDAS's mixture-of-Laplacians cross-entropy and the uni-modal Laplacian CE.

Both compare a predicted distribution over disparity bins with a target distribution::

    loss(pixel) = -sum_{d=0}^{D-1} target_d * log pred_d

averaged over the valid pixels (``reduction="mean"``), summed (``"sum"``) or returned per pixel
(``"none"``: a (B, H, W) map, zero on invalid pixels). With deep supervision (``pred`` a
sequence of volumes, e.g. PSMNet's three outputs) the per-output losses are combined with
``weights`` (one per output; :data:`PSMNET_WEIGHTS`, :data:`GWCNET_WEIGHTS`,
:data:`PCWNET_WEIGHTS` are the upstream ones).

Valid pixels (preset ``"paper"``, the default): ``disp`` finite and ``0 < disp < D`` (both
bounds strict; only checked when ``disp`` is given), the target has weight (some slot with
``w > 0``, for a dense target ``sum_d target_d > 0``) and ``valid_mask`` (if given) is true.
Preset ``"official"`` applies the release's rule instead: ``0 < disp <= D - 1`` and the
release's rendered target sums to 1 within ``atol = 1e-3`` (``torch.isclose``), see
:func:`mixture_laplacian_ce`.

Memory: the target is never kept dense. The losses run through a custom autograd Function that
renders the target from the (B, K, 3, H, W) parameters in row chunks, in forward and again in
backward: it saves only per-pixel coefficients (3 x B*K*H*W) and the valid mask besides the
predictions the caller holds, and its work space is a few row chunks (``chunk_elements``,
:func:`midas_loss.mixture.default_chunk_elements`), never the (B, K, D, H, W) tensor. On CPU
the chunks are spread over ``torch.get_num_threads()`` worker threads (see
:func:`midas_loss.mixture._for_chunks`); the result does not depend on the thread count.

Numerics: computed in float32 (float64 for float64 inputs) whatever the prediction's dtype, so
fp16 and bf16 predictions work; probabilities are clamped at ``torch.finfo(pred.dtype).tiny``
(the dtype's smallest normal number: 6.1e-5 in float16, 1.2e-38 in bfloat16 and float32) before
the log, so that ``t / p`` and hence the gradient, returned in the prediction's dtype, stay
finite (the release's ``log(p + 1e-30)`` is ``log(0)`` in fp16). Entries below the floor get the
clamp's zero gradient; in float16 this means subnormal probabilities count as 6.1e-5. Logits go
through ``log_softmax``. No host synchronisation and no Python branch on tensor values: an
all-invalid batch gives a zero loss that is still connected to ``pred`` (zero gradients). The
target is a constant: no gradient flows to mode parameters (a dense target that requires grad
gets one).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .core.checks import (
    _shape,
    check_choice,
    check_disparity,
    check_floating,
    check_length,
    check_logits,
    check_mask,
    check_number,
    check_params,
    check_same_device,
    check_tensor,
    check_volume,
)
from .kernels.mixture_ce import MixtureCE
from .mixture import MIN_SCALE, _compute_dtype, _mixture_coefficients, default_chunk_elements
from .presets import PRESETS, official_label_correction

__all__ = [
    "GWCNET_WEIGHTS",
    "OFFICIAL_SUM_ATOL",
    "PCWNET_WEIGHTS",
    "PSMNET_WEIGHTS",
    "REDUCTIONS",
    "LaplacianCE",
    "MixtureLaplacianCE",
    "laplacian_ce",
    "mixture_laplacian_ce",
]

#: Deep-supervision weights of PSMNet's three outputs (stacked hourglass).
PSMNET_WEIGHTS: tuple[float, ...] = (0.5, 0.7, 1.0)
#: Deep-supervision weights of GwcNet's four outputs.
GWCNET_WEIGHTS: tuple[float, ...] = (0.5, 0.5, 0.7, 1.0)
#: Deep-supervision weights of PCWNet's five outputs.
PCWNET_WEIGHTS: tuple[float, ...] = (0.5, 0.5, 0.5, 0.7, 1.0)

REDUCTIONS: tuple[str, ...] = ("mean", "sum", "none")

#: Tolerance of the official preset's "target sums to 1" test (``torch.isclose(.., atol=1e-3)``).
OFFICIAL_SUM_ATOL: float = 1e-3
_OFFICIAL_SUM_RTOL = 1e-5  # torch.isclose's default, which the release uses
#: The release divides the mixture by its sum clamped to this range before its test.
_OFFICIAL_NORM_RANGE = (1e-3, 1e3)


def _predictions(pred: Any, from_logits: bool, num_bins: int | None) -> list[Tensor]:
    """``pred`` as a non-empty list of (B, D, H, W) volumes of one shape and device."""
    if isinstance(pred, Tensor):
        items, names = [pred], ["pred"]
    elif isinstance(pred, Sequence) and not isinstance(pred, (str, bytes)):
        items = list(pred)
        names = [f"pred[{i}]" for i in range(len(items))]
        if not items:
            raise ValueError(
                "pred: expected a volume (B, D, H, W) or a non-empty sequence of them, got an empty sequence"
            )
    else:
        raise TypeError(
            f"pred: expected a torch.Tensor (B, D, H, W) or a sequence of them, got {type(pred).__name__}"
        )
    check = check_logits if from_logits else check_volume
    for name, p in zip(names, items, strict=True):
        check(name, p, check_values=False)
    first = items[0]
    if num_bins is not None and first.shape[1] != num_bins:
        raise ValueError(
            f"{names[0]}: expected D = num_bins = {num_bins} bins in dim 1 of (B, D, H, W), "
            f"got shape {_shape(first)}"
        )
    for name, p in zip(names[1:], items[1:], strict=True):
        if p.shape != first.shape:
            raise ValueError(
                f"{name}: expected the shape of {names[0]}, (B, D, H, W) = {_shape(first)}, got {_shape(p)}"
            )
    check_same_device(names, items)
    return items


def _weights(weights: Any, n: int) -> list[float]:
    if weights is None:
        return [1.0] * n
    if isinstance(weights, (str, bytes)) or not isinstance(weights, Sequence):
        raise TypeError(
            f"weights: expected a sequence of numbers (one per prediction), got {type(weights).__name__}"
        )
    check_length("weights", weights, n, "prediction in pred")
    return [float(check_number(f"weights[{i}]", x)) for i, x in enumerate(weights)]


def _reduce(maps: Tensor, weights: list[float], valid: Tensor, reduction: str) -> Tensor:
    """Combine the (N, B, H, W) CE maps with the per-output weights and reduce."""
    # Python-float scaling: no host-to-device copy of the weights.
    per_pixel = maps[0] * weights[0]
    for i in range(1, len(weights)):
        per_pixel = per_pixel + maps[i] * weights[i]
    if reduction == "none":
        return per_pixel
    total = per_pixel.sum()
    if reduction == "sum":
        return total
    count = valid.sum().to(maps.dtype).clamp_min(1.0)
    return total / count


def _official_sum_ok(total: Tensor) -> Tensor:
    """The release's ``isclose(target.sum(D), 1, atol=1e-3)`` for a mixture of total weight
    ``total``, which the release divides by ``total.clamp(1e-3, 1e3)``."""
    s = total / total.clamp(*_OFFICIAL_NORM_RANGE)
    return torch.isclose(s, torch.ones_like(s), rtol=_OFFICIAL_SUM_RTOL, atol=OFFICIAL_SUM_ATOL)


def _disp_ok(disp: Tensor, num_bins: int, preset: str, cdtype: torch.dtype) -> Tensor:
    dd = disp.to(cdtype)
    if preset == "official":
        return (dd > 0) & (dd <= num_bins - 1)  # NaN compares false
    return torch.isfinite(dd) & (dd > 0) & (dd < num_bins)


def _run(
    preds: list[Tensor],
    *,
    coeffs: tuple[Tensor, Tensor, Tensor] | None,
    dense: Tensor | None,
    valid: Tensor,
    weights: list[float],
    from_logits: bool,
    reduction: str,
    cdtype: torch.dtype,
    chunk_elements: int,
) -> Tensor:
    num_bins = preds[0].shape[1]
    mu_c, inv_b, log_c = coeffs if coeffs is not None else (None, None, None)
    maps = MixtureCE.apply(
        mu_c, inv_b, log_c, dense, valid, from_logits, chunk_elements, num_bins, cdtype, *preds
    )
    return _reduce(maps, weights, valid, reduction)


def mixture_laplacian_ce(
    pred: Tensor | Sequence[Tensor],
    target: Tensor,
    disp: Tensor | None = None,
    valid_mask: Tensor | None = None,
    *,
    num_bins: int | None = None,
    weights: Sequence[float] | None = None,
    from_logits: bool = False,
    reduction: str = "mean",
    preset: str = "paper",
    min_scale: float = MIN_SCALE,
    chunk_elements: int | None = None,
) -> Tensor:
    """Cross-entropy between predicted distributions and MIDAS's mixture-of-Laplacians target.

    ``loss(pixel) = -sum_d t_d log p_d`` with ``t`` the rendered mixture
    (:func:`midas_loss.mixture.render_mixture`) of ``target``'s modes, or ``target`` itself if
    it is dense; reduced over the valid pixels.

    Valid pixels:

    * ``preset="paper"``: ``disp`` finite and ``0 < disp < D`` (strict; skipped when
      ``disp`` is None), the target has weight (a slot with finite ``w > 0``, mu, b; for a dense
      target ``sum_d t_d > 0``), and ``valid_mask`` true where given.
    * ``preset="official"`` (the authors' release, ``train.py``): the parameters first go
      through :func:`midas_loss.presets.official_label_correction` (slot 0 gets
      ``w0 = max(w0, sum of other w)``, ``mu0 = disp``, ``b0`` re-centred on 0.8 and clamped to
      [0.6, 1.0]); the release then divides the mixture by its total weight clamped to
      [1e-3, 1e3] and keeps pixels with ``0 < disp <= D - 1`` whose target sums to 1
      (``isclose(sum, 1, atol=1e-3)``), which is applied here exactly (the sum from the closed
      form, equal to the dense sum up to float rounding), together with ``valid_mask``. ``disp``
      is required. A dense target is used as given (no correction) under the same rule. The
      mean is over the valid pixels, which is the release's ``mask.sum() / 192`` at D = 192.
      Deliberate difference: probabilities are clamped at ``finfo(dtype).tiny`` instead of the
      release's ``log(p + 1e-30)`` (the same in float32 for ``p > ~2e-23``; the release's form
      is ``log(0)`` in float16).

    Args:
        pred: Probabilities (B, D, H, W), or logits with ``from_logits=True``, or a sequence of
            such volumes (deep supervision, one shape).
        target: Mode parameters (B, K, 3, H, W), channels (w, mu, b), or a dense target
            distribution (B, D, H, W) (told apart by rank). Treated as a constant (no gradient),
            except that a dense target that requires grad gets one.
        disp: Ground-truth disparity (B, H, W), NaN/inf marking invalid pixels.
        valid_mask: Optional boolean mask (B, H, W) of pixels to use.
        num_bins: Expected D (e.g. max_disp = 192); None takes D from ``pred``.
        weights: One weight per prediction when ``pred`` is a sequence (error if the lengths
            differ); None weighs each output 1.
        from_logits: ``pred`` holds logits (log_softmax is applied over D).
        reduction: ``"mean"`` over valid pixels, ``"sum"``, or ``"none"`` (per-pixel (B, H, W)
            map, zero on invalid pixels, weighted sum over the outputs).
        preset: ``"paper"`` or ``"official"``.
        min_scale: Floor of the Laplace scales (:data:`midas_loss.mixture.MIN_SCALE`).
        chunk_elements: Size of one rendering chunk in elements (speed/memory only); None
            picks :func:`midas_loss.mixture.default_chunk_elements` for the device.

    Returns:
        A scalar (``"mean"``, ``"sum"``) or (B, H, W) map (``"none"``) in float32, or float64
        when ``pred`` or ``target`` is float64.

    Shape:
        - pred: (B, D, H, W) or a sequence of them
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - disp, valid_mask: (B, H, W)
    """
    if num_bins is not None:
        num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    preds = _predictions(pred, bool(from_logits), num_bins)
    wts = _weights(weights, len(preds))
    check_choice("reduction", reduction, REDUCTIONS)
    check_choice("preset", preset, PRESETS)
    check_number("min_scale", min_scale, minimum=0.0, strict_min=True)
    if chunk_elements is None:
        chunk_elements = default_chunk_elements(preds[0].device)
    check_number("chunk_elements", chunk_elements, minimum=1, integer=True)
    b_, d, h, w = preds[0].shape

    target = check_floating("target", check_tensor("target", target))
    if target.dim() not in (4, 5):
        raise ValueError(
            "target: expected mode parameters (B, K, 3, H, W) or a dense distribution "
            f"(B, D, H, W), got shape {_shape(target)}"
        )
    if target.dim() == 5:
        check_params("target", target)
        if (target.shape[0], target.shape[3], target.shape[4]) != (b_, h, w):
            raise ValueError(
                f"target: expected mode parameters (B, K, 3, H, W) with (B, H, W) = {(b_, h, w)} "
                f"as in pred, got shape {_shape(target)}"
            )
    elif tuple(target.shape) != (b_, d, h, w):
        raise ValueError(
            f"target: expected a dense distribution of the shape of pred, (B, D, H, W) = "
            f"{(b_, d, h, w)}, got shape {_shape(target)}"
        )
    tensors, names = [preds[0], target], ["pred", "target"]
    if disp is not None:
        disp = check_disparity("disp", disp, b_, h, w)
        tensors.append(disp)
        names.append("disp")
    elif preset == "official":
        raise ValueError(
            "disp: preset='official' needs the ground-truth disparity (B, H, W), got None"
        )
    if valid_mask is not None:
        valid_mask = check_mask("valid_mask", valid_mask, b_, h, w)
        tensors.append(valid_mask)
        names.append("valid_mask")
    check_same_device(names, tensors)

    cdtype = _compute_dtype(*preds, target)
    coeffs = None
    dense = None
    with torch.no_grad():
        if target.dim() == 5:
            params = target.detach()
            if preset == "official":
                params = official_label_correction(params.to(cdtype), disp)
                total = _mixture_coefficients(params, d, min_scale, cdtype)[3]
                norm = total.clamp(*_OFFICIAL_NORM_RANGE)
                mu_c, inv_b, log_c, _ = _mixture_coefficients(params, d, min_scale, cdtype, norm)
                has_target = _official_sum_ok(total)
            else:
                mu_c, inv_b, log_c, total = _mixture_coefficients(params, d, min_scale, cdtype)
                has_target = total > 0
            coeffs = (mu_c, inv_b, log_c)
        else:
            t_sum = target.detach().to(cdtype).sum(1)
            has_target = _official_sum_ok(t_sum) if preset == "official" else t_sum > 0
        valid = has_target
        if disp is not None:
            valid = valid & _disp_ok(disp, d, preset, cdtype)
        if valid_mask is not None:
            valid = valid & valid_mask
    if target.dim() == 4:
        dense = target
    return _run(
        preds,
        coeffs=coeffs,
        dense=dense,
        valid=valid,
        weights=wts,
        from_logits=bool(from_logits),
        reduction=reduction,
        cdtype=cdtype,
        chunk_elements=int(chunk_elements),
    )


def laplacian_ce(
    pred: Tensor | Sequence[Tensor],
    disp: Tensor,
    valid_mask: Tensor | None = None,
    *,
    num_bins: int | None = None,
    scale: float = 0.8,
    weights: Sequence[float] | None = None,
    from_logits: bool = False,
    reduction: str = "mean",
    chunk_elements: int | None = None,
) -> Tensor:
    """Uni-modal Laplacian cross-entropy (PDSNet's UMCE; the ensemble's pre-training loss).

    The target is ``softmax_d(-|d - disp| / scale)`` over ``d = 0..D-1``: the single mode
    ``(w = 1, mu = disp, b = scale)`` of :func:`mixture_laplacian_ce`, with the same interface,
    masks, reductions and numerics. Valid pixels: ``disp`` finite and ``0 < disp < D`` (strict),
    and ``valid_mask`` true where given. ``scale`` is used as given (not floored at
    :data:`~midas_loss.mixture.MIN_SCALE`).

    Args:
        pred: Probabilities (B, D, H, W), or logits with ``from_logits=True``, or a sequence.
        disp: Ground-truth disparity (B, H, W); NaN/inf mark invalid pixels.
        valid_mask: Optional boolean mask (B, H, W).
        num_bins: Expected D; None takes it from ``pred``.
        scale: Laplace scale of the target (> 0), 0.8 by default.
        weights, from_logits, reduction, chunk_elements: as in :func:`mixture_laplacian_ce`.

    Returns:
        Scalar or (B, H, W) map, float32 (float64 for float64 input).
    """
    if num_bins is not None:
        num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    scale = float(check_number("scale", scale, minimum=0.0, strict_min=True))
    preds = _predictions(pred, bool(from_logits), num_bins)
    b_, _d, h, w = preds[0].shape
    disp = check_disparity("disp", disp, b_, h, w)
    finite = torch.isfinite(disp)
    cdtype = _compute_dtype(*preds, disp)
    dd = torch.where(
        finite, disp.detach(), torch.zeros((), dtype=disp.dtype, device=disp.device)
    ).to(cdtype)
    params = torch.stack((finite.to(cdtype), dd, torch.full_like(dd, scale)), dim=1).unsqueeze(1)
    return mixture_laplacian_ce(
        preds if not isinstance(pred, Tensor) else preds[0],
        params,
        disp,
        valid_mask,
        num_bins=num_bins,
        weights=weights,
        from_logits=from_logits,
        reduction=reduction,
        preset="paper",
        min_scale=min(MIN_SCALE, scale),
        chunk_elements=chunk_elements,
    )


class MixtureLaplacianCE(nn.Module):
    """Module form of :func:`mixture_laplacian_ce` (MIDAS's training loss).

    Args:
        num_bins: D, the number of disparity bins (the network's max_disp, e.g. 192); the
            predictions must have it.
        weights: Deep-supervision weights, one per output (e.g. :data:`PSMNET_WEIGHTS`).
        from_logits: Predictions are logits.
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        preset: ``"paper"`` or ``"official"`` (see :func:`mixture_laplacian_ce`).
        min_scale: Floor of the Laplace scales.

    Shape:
        - pred: (B, D, H, W) or a sequence of them
        - target: (B, K, 3, H, W) mode parameters or (B, D, H, W) dense
        - disp, valid_mask: (B, H, W), optional (disp required by ``preset="official"``)
        - output: scalar, or (B, H, W) for ``reduction="none"``
    """

    def __init__(
        self,
        num_bins: int,
        *,
        weights: Sequence[float] | None = None,
        from_logits: bool = False,
        reduction: str = "mean",
        preset: str = "paper",
        min_scale: float = MIN_SCALE,
    ) -> None:
        super().__init__()
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        if weights is not None:
            weights = tuple(float(check_number(f"weights[{i}]", x)) for i, x in enumerate(weights))
        self.weights = weights
        self.from_logits = bool(from_logits)
        self.reduction = check_choice("reduction", reduction, REDUCTIONS)
        self.preset = check_choice("preset", preset, PRESETS)
        self.min_scale = float(check_number("min_scale", min_scale, minimum=0.0, strict_min=True))

    def forward(
        self,
        pred: Tensor | Sequence[Tensor],
        target: Tensor,
        disp: Tensor | None = None,
        valid_mask: Tensor | None = None,
    ) -> Tensor:
        return mixture_laplacian_ce(
            pred,
            target,
            disp,
            valid_mask,
            num_bins=self.num_bins,
            weights=self.weights,
            from_logits=self.from_logits,
            reduction=self.reduction,
            preset=self.preset,
            min_scale=self.min_scale,
        )

    def extra_repr(self) -> str:
        return (
            f"num_bins={self.num_bins}, weights={self.weights}, from_logits={self.from_logits}, "
            f"reduction={self.reduction!r}, preset={self.preset!r}"
        )


class LaplacianCE(nn.Module):
    """Module form of :func:`laplacian_ce` (uni-modal Laplacian CE, scale 0.8 by default).

    Shape:
        - pred: (B, D, H, W) or a sequence of them
        - disp, valid_mask: (B, H, W)
        - output: scalar, or (B, H, W) for ``reduction="none"``
    """

    def __init__(
        self,
        num_bins: int,
        scale: float = 0.8,
        *,
        weights: Sequence[float] | None = None,
        from_logits: bool = False,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        self.scale = float(check_number("scale", scale, minimum=0.0, strict_min=True))
        if weights is not None:
            weights = tuple(float(check_number(f"weights[{i}]", x)) for i, x in enumerate(weights))
        self.weights = weights
        self.from_logits = bool(from_logits)
        self.reduction = check_choice("reduction", reduction, REDUCTIONS)

    def forward(
        self,
        pred: Tensor | Sequence[Tensor],
        disp: Tensor,
        valid_mask: Tensor | None = None,
    ) -> Tensor:
        return laplacian_ce(
            pred,
            disp,
            valid_mask,
            num_bins=self.num_bins,
            scale=self.scale,
            weights=self.weights,
            from_logits=self.from_logits,
            reduction=self.reduction,
        )

    def extra_repr(self) -> str:
        return (
            f"num_bins={self.num_bins}, scale={self.scale}, weights={self.weights}, "
            f"from_logits={self.from_logits}, reduction={self.reduction!r}"
        )
