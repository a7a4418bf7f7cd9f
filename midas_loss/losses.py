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
:func:`midas_loss.kernels.render.for_chunks`); the result does not depend on the thread count.
On an accelerator (and under ``MIDAS_SCHEDULE=device``) a chunk is the whole work space of
:data:`~midas_loss.kernels.chunks.RENDER_DEVICE_ELEMENTS` elements and costs a fixed number of
operations (kernel launches): forward + backward of three heads is about 115 operations plus 34
per further chunk, whatever H, W, D and K (:mod:`midas_loss.kernels.mixture_ce`). Under
``torch.compile`` the loss is one differentiable expression that compiles with
``fullgraph=True``.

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
    check_bool,
    check_choice,
    check_disparity,
    check_mask,
    check_number,
    check_predictions,
    check_same_device,
    check_target,
    check_weights,
)
from .core.dtypes import compute_dtype
from .core.masks import valid_disparity
from .kernels.mixture_ce import mixture_ce
from .kernels.render import mixture_coefficients
from .mixture import AT_MOST_ONE, MIN_SCALE, default_chunk_elements
from .official import OFFICIAL_SUM_ATOL, official_loss_target
from .presets import PRESETS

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


def _reduce(per_pixel: Tensor, valid: Tensor, reduction: str) -> Tensor:
    """Reduce the weighted (B, H, W) CE map (zero on invalid pixels)."""
    if reduction == "none":
        return per_pixel
    total = per_pixel.sum()
    if reduction == "sum":
        return total
    return total / valid.sum().to(per_pixel.dtype).clamp_min(1.0)


def _paper_target(
    target: Tensor, disp: Tensor | None, num_bins: int, min_scale: float, dtype: torch.dtype, normalize: bool
) -> tuple[tuple[Tensor, Tensor, Tensor] | None, Tensor]:
    """Rendering coefficients (None for a dense target) and valid pixels, preset ``"paper"``."""
    if target.dim() == 5:
        mu_c, inv_b, log_c, total = mixture_coefficients(
            target, num_bins, min_scale, dtype, norm_range=None if normalize else AT_MOST_ONE
        )
        coeffs: tuple[Tensor, Tensor, Tensor] | None = (mu_c, inv_b, log_c)
        valid = total > 0
    else:
        coeffs = None
        valid = target.to(dtype).sum(1) > 0
    if disp is not None:
        valid = valid & valid_disparity(disp.to(dtype), num_bins)
    return coeffs, valid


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
    normalize: bool = True,
) -> Tensor:
    """Cross-entropy between predicted distributions and MIDAS's mixture-of-Laplacians target.

    ``loss(pixel) = -sum_d t_d log p_d`` with ``t`` the rendered mixture
    (:func:`midas_loss.mixture.render_mixture`) of ``target``'s modes, or ``target`` itself if
    it is dense; reduced over the valid pixels.

    Valid pixels:

    * ``preset="paper"``: ``disp`` finite and ``0 < disp < D`` (strict; skipped when
      ``disp`` is None), the target has weight (a slot with finite ``w > 0``, mu, b; for a dense
      target ``sum_d t_d > 0``), and ``valid_mask`` true where given.
    * ``preset="official"`` (the authors' release, ``train.py``; :mod:`midas_loss.official.loss`):
      slot 0 is corrected by :func:`midas_loss.official_label_correction`, the mixture is
      divided by its total weight clamped to [1e-3, 1e3], and the pixels kept are those with
      ``0 < disp <= D - 1`` whose target sums to 1 (``isclose(sum, 1, atol=1e-3)``), and
      ``valid_mask`` true where given. ``disp`` is required; a dense target is used as given
      under the same rule. The mean over the valid pixels is the release's ``mask.sum() / 192``
      at D = 192. Deliberate difference: probabilities are clamped at ``finfo(dtype).tiny``
      instead of the release's ``log(p + 1e-30)`` (``log(0)`` in float16).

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
        normalize: Divide the mixture by its total weight (True, MIDAS) or by ``max(total, 1)``
            (False: weights summing to at most 1 are used as given, the ADL release's target,
            :class:`~midas_loss.ADLTarget`). Mode parameters and preset ``"paper"`` only.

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
    preds = check_predictions(pred, bool(from_logits), num_bins)
    wts = check_weights(weights, len(preds))
    check_choice("reduction", reduction, REDUCTIONS)
    check_choice("preset", preset, PRESETS)
    check_number("min_scale", min_scale, minimum=0.0, strict_min=True)
    if chunk_elements is None:
        chunk_elements = default_chunk_elements(preds[0].device)
    check_number("chunk_elements", chunk_elements, minimum=1, integer=True)
    check_bool("normalize", normalize)
    b_, d, h, w = preds[0].shape

    target = check_target(target, (b_, d, h, w))
    if not normalize and (preset != "paper" or target.dim() != 5):
        raise ValueError(
            "normalize: expected True with preset='official' or a dense target (it applies to mode "
            f"parameters under preset='paper'), got False with preset={preset!r} and a target of shape {tuple(target.shape)}"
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

    cdtype = compute_dtype(*(p.dtype for p in preds), target.dtype)
    with torch.no_grad():
        if preset == "official":
            coeffs, valid = official_loss_target(target, disp, d, min_scale, cdtype)
        else:
            coeffs, valid = _paper_target(target, disp, d, min_scale, cdtype, normalize)
        if valid_mask is not None:
            valid = valid & valid_mask
    dense = target if target.dim() == 4 else None
    per_pixel = mixture_ce(
        coeffs, dense, valid, wts, bool(from_logits), int(chunk_elements), d, cdtype, preds
    )
    return _reduce(per_pixel, valid, reduction)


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
        weights: As in :func:`mixture_laplacian_ce`.
        from_logits: As in :func:`mixture_laplacian_ce`.
        reduction: As in :func:`mixture_laplacian_ce`.
        chunk_elements: As in :func:`mixture_laplacian_ce`.

    Returns:
        Scalar or (B, H, W) map, float32 (float64 for float64 input).
    """
    if num_bins is not None:
        num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    scale = float(check_number("scale", scale, minimum=0.0, strict_min=True))
    preds = check_predictions(pred, bool(from_logits), num_bins)
    b_, _d, h, w = preds[0].shape
    disp = check_disparity("disp", disp, b_, h, w)
    finite = torch.isfinite(disp)
    cdtype = compute_dtype(*(p.dtype for p in preds), disp.dtype)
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


class _HeadLoss(nn.Module):
    """What every loss module over the heads' distributions shares, validated once: D, the
    heads' deep-supervision weights, logits or probabilities, the reduction. Internal to
    :mod:`midas_loss` (the loss modules derive from it)."""

    def __init__(
        self, num_bins: int, weights: Sequence[float] | None, from_logits: bool, reduction: str
    ) -> None:
        super().__init__()
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        if weights is not None:
            weights = tuple(float(check_number(f"weights[{i}]", x)) for i, x in enumerate(weights))
        self.weights = weights
        self.from_logits = bool(from_logits)
        self.reduction = check_choice("reduction", reduction, REDUCTIONS)

    def _heads(self) -> dict[str, Any]:
        """The shared options as the loss functions' keyword arguments."""
        return {
            "num_bins": self.num_bins,
            "weights": self.weights,
            "from_logits": self.from_logits,
            "reduction": self.reduction,
        }

    def _options(self) -> dict[str, Any]:
        """What ``repr`` shows: the shared options, then the subclass's own."""
        return self._heads()

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self._options().items())


class MixtureLaplacianCE(_HeadLoss):
    """Module form of :func:`mixture_laplacian_ce` (MIDAS's training loss).

    Args:
        num_bins: D, the number of disparity bins (the network's max_disp, e.g. 192); the
            predictions must have it.
        weights: Deep-supervision weights, one per output (e.g. :data:`PSMNET_WEIGHTS`).
        from_logits: Predictions are logits.
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        preset: ``"paper"`` or ``"official"`` (see :func:`mixture_laplacian_ce`).
        min_scale: Floor of the Laplace scales.
        normalize: Divide each mixture by its total weight (True) or by ``max(total, 1)``
            (False, the ADL release's target; see :func:`mixture_laplacian_ce`).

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
        normalize: bool = True,
    ) -> None:
        super().__init__(num_bins, weights, from_logits, reduction)
        self.preset = check_choice("preset", preset, PRESETS)
        self.min_scale = float(check_number("min_scale", min_scale, minimum=0.0, strict_min=True))
        check_bool("normalize", normalize)
        if not normalize and self.preset != "paper":
            raise ValueError(f"normalize: expected True with preset={self.preset!r} (False is for preset='paper'), got False")
        self.normalize = normalize

    def forward(
        self,
        pred: Tensor | Sequence[Tensor],
        target: Tensor,
        disp: Tensor | None = None,
        valid_mask: Tensor | None = None,
    ) -> Tensor:
        return mixture_laplacian_ce(
            pred, target, disp, valid_mask, preset=self.preset, min_scale=self.min_scale,
            normalize=self.normalize, **self._heads(),
        )

    def _options(self) -> dict[str, Any]:
        return {**self._heads(), "preset": self.preset, "normalize": self.normalize}


class LaplacianCE(_HeadLoss):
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
        super().__init__(num_bins, weights, from_logits, reduction)
        self.scale = float(check_number("scale", scale, minimum=0.0, strict_min=True))

    def forward(
        self,
        pred: Tensor | Sequence[Tensor],
        disp: Tensor,
        valid_mask: Tensor | None = None,
    ) -> Tensor:
        return laplacian_ce(pred, disp, valid_mask, scale=self.scale, **self._heads())

    def _options(self) -> dict[str, Any]:
        return {"num_bins": self.num_bins, "scale": self.scale, **self._heads()}
