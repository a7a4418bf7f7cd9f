"""Cross-entropy against a dense target distribution: :func:`distribution_ce`, :class:`DistributionCE`.

The loss of the dense members of the target family (:class:`~midas_loss.DistillationTarget`'s
``kd``, ``average``, ``entropy`` and ``confidence``, or any (B, D, H, W) distribution)::

    loss(pixel) = -sum_{d=0}^{D-1} t_d * log p_d

It is :func:`~midas_loss.mixture_laplacian_ce` with a dense target, so head weights, valid
masks, reductions, dtype handling and AMP behave exactly as in :class:`~midas_loss.MixtureLaplacianCE`
(a training loop switches loss with :func:`~midas_loss.loss_for_target` and nothing else).
Valid pixels: the target has mass (``sum_d t_d > 0``), ``disp`` (if given) is finite with
``0 < disp < D``, and ``valid_mask`` (if given) is true. The target is used as given (not
renormalised) and is a constant unless it requires grad.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from .core.checks import check_floating, check_rank
from .losses import _HeadLoss, mixture_laplacian_ce

__all__ = ["DistributionCE", "distribution_ce"]


def distribution_ce(
    pred: Tensor | Sequence[Tensor],
    target: Tensor,
    disp: Tensor | None = None,
    valid_mask: Tensor | None = None,
    *,
    num_bins: int | None = None,
    weights: Sequence[float] | None = None,
    from_logits: bool = False,
    reduction: str = "mean",
    chunk_elements: int | None = None,
) -> Tensor:
    """Cross-entropy between predicted distributions and a dense target distribution.

    Args:
        pred: Probabilities (B, D, H, W), logits with ``from_logits=True``, or a sequence of
            such volumes (deep supervision).
        target: The target distribution over the D bins of ``pred``.
        disp: Ground-truth disparity; when given, pixels without a valid label are left out.
        valid_mask: Optional boolean mask of pixels to use.
        num_bins: Expected D; None takes D from ``pred``.
        weights: As in :func:`~midas_loss.mixture_laplacian_ce`.
        from_logits: As in :func:`~midas_loss.mixture_laplacian_ce`.
        reduction: As in :func:`~midas_loss.mixture_laplacian_ce`.
        chunk_elements: As in :func:`~midas_loss.mixture_laplacian_ce`.

    Returns:
        A scalar (``"mean"``, ``"sum"``) or (B, H, W) map (``"none"``) in float32 (float64 for
        float64 input).

    Shape:
        - pred: (B, D, H, W) or a sequence of them
        - target: (B, D, H, W)
        - disp, valid_mask: (B, H, W)

    Example:
        >>> t = torch.softmax(torch.randn(1, 8, 2, 2), 1)
        >>> bool(distribution_ce(t, t) <= distribution_ce(torch.full_like(t, 1 / 8), t))
        True
    """
    check_rank("target", check_floating("target", target), 4, "(B, D, H, W), a dense distribution")
    return mixture_laplacian_ce(
        pred, target, disp, valid_mask, num_bins=num_bins, weights=weights, from_logits=from_logits,
        reduction=reduction, chunk_elements=chunk_elements,
    )


class DistributionCE(_HeadLoss):
    """Module form of :func:`distribution_ce`, the loss of the dense targets.

    Args:
        num_bins: D; the predictions and the target must have it.
        weights: Deep-supervision weights, one per output (e.g. :data:`~midas_loss.PSMNET_WEIGHTS`).
        from_logits: Predictions are logits.
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.

    Shape:
        - pred: (B, D, H, W) or a sequence of them
        - target: (B, D, H, W)
        - disp, valid_mask: (B, H, W), optional
        - output: scalar, or (B, H, W) for ``reduction="none"``
    """

    def __init__(
        self,
        num_bins: int,
        *,
        weights: Sequence[float] | None = None,
        from_logits: bool = False,
        reduction: str = "mean",
    ) -> None:
        super().__init__(num_bins, weights, from_logits, reduction)

    def forward(
        self,
        pred: Tensor | Sequence[Tensor],
        target: Tensor,
        disp: Tensor | None = None,
        valid_mask: Tensor | None = None,
    ) -> Tensor:
        return distribution_ce(pred, target, disp, valid_mask, **self._heads())
