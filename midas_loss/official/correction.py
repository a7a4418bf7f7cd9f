"""The release's training-time label correction (``preset="official"``).

The official preset's stored parameters keep the fused mu of the label cluster; at training
time the release (xxxupeng/MIDAS at 98b5a0f, ``train.py``, ``mode_correction``) corrects slot 0
before rendering. :func:`midas_loss.mixture_laplacian_ce` applies it with ``preset="official"``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.checks import check_number
from ..core.dtypes import compute_dtype
from .clustering import check_slots_and_label

__all__ = ["official_label_correction"]


def official_label_correction(
    params: Tensor,
    disp: Tensor,
    *,
    label_scale: float | None = None,
    scale_range: tuple[float, float] = (0.6, 1.0),
) -> Tensor:
    """Training-time correction of the label cluster (slot 0), as the authors' release applies it.

    With ``w``, ``mu``, ``b`` the channels of slot 0 and ``others`` the summed weight of slots
    1..K-1 (``mode_correction`` in the release's ``train.py``)::

        w0  = max(w0, others)
        mu0 = disp
        b0  = clamp(b0 - mean(b0) + centre, *scale_range)

    where ``mean(b0)`` is taken over the whole batch tensor (every pixel of every image, valid
    or not), as in the release, and ``centre`` is the midpoint of ``scale_range``
    (``(0.6 + 1.0) / 2 = 0.8``, which equals the paper's label scale) unless ``label_scale``
    is given. The mean is reduced in float32 or wider.

    Deviation from the release: pixels whose ``disp`` is not finite get ``w0 = 0`` and
    ``mu0 = 0`` (the release writes the NaN/inf label into mu0, which renders NaN); they are
    masked in the loss anyway.

    Args:
        params: Mode parameters, label cluster in slot 0.
        disp: Ground-truth disparity.
        label_scale: Centre of the corrected scales; ``None`` (default) uses the midpoint of
            ``scale_range``, as the release does.
        scale_range: Bounds (low, high) of the corrected b0.

    Returns:
        Corrected parameters, a new tensor (the input is not modified).

    Shape:
        - params: (B, K, 3, H, W)
        - disp: (B, H, W)
        - output: (B, K, 3, H, W)
    """
    params, disp = check_slots_and_label("params", params, disp)
    low, high = scale_range
    check_number("scale_range[0]", low, minimum=0.0, strict_min=True)
    check_number("scale_range[1]", high, minimum=low)
    if label_scale is None:
        centre = (low + high) / 2
    else:
        centre = check_number("label_scale", label_scale, minimum=0.0, strict_min=True)
    w0, _, b0 = params[:, 0].unbind(1)
    others = params[:, 1:, 0].sum(1)
    missing = (disp.abs() < float("inf")).logical_not_()  # NaN or infinite
    acc = compute_dtype(b0.dtype)  # float32 or wider
    b0_mean = b0.to(acc).mean() if b0.numel() else b0.new_zeros((), dtype=acc)
    slot0 = torch.stack(
        (
            torch.maximum(w0, others).masked_fill_(missing, 0.0),
            disp.to(params.dtype).masked_fill(missing, 0.0),
            (b0.to(acc) - b0_mean + centre).clamp(low, high).to(params.dtype),
        ),
        1,
    )
    # A new tensor: slot 0 replaced, the other slots copied (about 20 operations in all).
    return torch.cat((slot0.unsqueeze(1), params[:, 1:]), 1)
