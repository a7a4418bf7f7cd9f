"""Running a stereo model on a pair: padding, autocast, unwrapping its output, cropping back.

Both offline jobs pad the pair with zeros at the top and on the right to a multiple of
``pad_to`` (as the PSMNet/GwcNet test loaders do), run the model, take its output (a tensor, or
the last entry of a list/tuple of them) and crop it back to the image: row ``r``, column ``c``
of the result is row ``r``, column ``c`` of the image.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.checks import check_choice, check_number
from ..estimators import argmax_disparity, dme, soft_argmin

__all__ = [
    "ESTIMATORS",
    "PRECISIONS",
    "Estimator",
    "Precision",
    "autocast_dtype",
    "model_output",
    "pad_to_multiple",
    "predict_disparity",
    "run_padded",
]

Estimator = Literal["dme", "soft_argmin", "argmax"]
Precision = Literal["fp32", "bf16", "fp16"]

#: The ``precision`` choices: no autocast, or autocast to bfloat16 / float16.
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "fp16")

#: Estimator name -> function (B, D, H, W) -> (B, H, W).
ESTIMATORS: dict[str, Callable[..., Tensor]] = {
    "dme": dme,
    "soft_argmin": soft_argmin,
    "argmax": argmax_disparity,
}


def pad_to_multiple(image: Tensor, multiple: int) -> tuple[Tensor, int, int]:
    """Zero-pad an image batch at the top and on the right to a multiple of ``multiple``.

    Args:
        image: Image batch.
        multiple: Both sides become multiples of this (1: no padding).

    Returns:
        ``(padded, top, right)``; image row ``r``, column ``c`` is padded row ``r + top``,
        column ``c``.

    Shape:
        - image: (B, C, H, W)
        - padded: (B, C, H + top, W + right)
    """
    check_number("multiple", multiple, minimum=1, integer=True)
    h, w = image.shape[-2:]
    top = -h % multiple
    right = -w % multiple
    if top or right:
        image = F.pad(image, (0, right, top, 0))
    return image, top, right


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a ``precision`` choice (``None`` for ``"fp32"``: no autocast)."""
    return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)


def model_output(output: Any, who: str, ranks: Sequence[int] = (4,)) -> Tensor:
    """The tensor a model returned: ``output`` itself or the last entry of a list/tuple.

    Args:
        output: What the model returned.
        who: The model in error messages, e.g. ``"ensemble member 0"`` or ``"model 'net'"``.
        ranks: Accepted numbers of dimensions: 4 for a probability volume (B, D, H, W), 3 for
            a disparity (B, H, W).

    Returns:
        The output tensor.

    Raises:
        ValueError: An empty sequence, or no tensor of an accepted rank.

    Shape:
        - output: (B, D, H, W) or, with 3 in ``ranks``, (B, H, W)
    """
    if isinstance(output, (list, tuple)):
        if not output:
            raise ValueError(f"{who}: returned an empty sequence")
        output = output[-1]
    if not isinstance(output, Tensor) or output.dim() not in ranks:
        got = tuple(output.shape) if isinstance(output, Tensor) else type(output).__name__
        expected = "a probability volume (B, D, H, W)"
        if 3 in ranks:
            expected += " or a disparity (B, H, W)"
        raise ValueError(f"{who}: expected {expected}, got {got}")
    return output


def run_padded(
    model: Callable[[Tensor, Tensor], Any],
    left: Tensor,
    right: Tensor,
    *,
    pad_to: int,
    cast: torch.dtype | None,
    who: str,
    ranks: Sequence[int] = (4,),
) -> Tensor:
    """Pad the pair, run ``model`` on it (under autocast to ``cast``), crop its output back.

    The caller chooses the grad mode (``torch.no_grad`` / ``torch.inference_mode``).

    Args:
        model: Called as ``model(left, right)`` on the padded pair.
        left: Normalised left images.
        right: Normalised right images.
        pad_to: Padding multiple (1: none).
        cast: Autocast dtype, or ``None`` for none.
        who: The model in error messages (see :func:`model_output`).
        ranks: Accepted output ranks (see :func:`model_output`).

    Returns:
        The output cropped to the image, float32.

    Raises:
        ValueError: An output that :func:`model_output` rejects, or one whose batch or spatial
            size is not that of the padded input.

    Shape:
        - left, right: (B, 3, H, W)
        - output: (B, D, H, W) or (B, H, W)
    """
    h, w = left.shape[-2:]
    lp, top, _ = pad_to_multiple(left, pad_to)
    rp, _, _ = pad_to_multiple(right, pad_to)
    ctx = (
        torch.autocast(lp.device.type, dtype=cast) if cast is not None else contextlib.nullcontext()
    )
    with ctx:
        out = model_output(model(lp, rp), who, ranks)
    expected = tuple(lp.shape[-2:])
    if tuple(out.shape[-2:]) != expected or out.shape[0] != left.shape[0]:
        raise ValueError(
            f"{who}: expected an output of batch {left.shape[0]} and spatial size "
            f"{expected} (the input padded to a multiple of {pad_to}), got shape "
            f"{tuple(out.shape)}"
        )
    return out[..., top : top + h, :w].float()


def predict_disparity(
    model: Callable[[Tensor, Tensor], Any],
    left: Tensor,
    right: Tensor,
    *,
    estimator: Estimator = "dme",
    pad_to: int = 32,
    precision: Precision = "fp32",
    name: str = "model",
) -> tuple[Tensor, int | None]:
    """Run a model on a padded pair and estimate the disparity of the unpadded image.

    The pair is zero-padded at the top and on the right to a multiple of ``pad_to``; the model
    returns a probability volume (or a sequence whose last entry is one), which is cropped back
    to the image and reduced by ``estimator``. A model returning a disparity map (B, H', W')
    directly is cropped and used as is (``estimator`` is then not applied).

    Args:
        model: Called as ``model(left, right)`` on the padded pair, under ``torch.no_grad``.
        left: Normalised left images.
        right: Normalised right images.
        estimator: ``"dme"``, ``"soft_argmin"`` or ``"argmax"``.
        pad_to: Padding multiple (1: none).
        precision: Autocast of the model: ``"fp32"`` (none), ``"bf16"`` or ``"fp16"``.
        name: The model's name, for error messages.

    Returns:
        ``(disparity, D)``: the disparity in pixels (float32) and the volume's D (``None`` for a
        model returning a disparity).

    Shape:
        - left, right: (B, 3, H, W)
        - disparity: (B, H, W)
    """
    check_choice("estimator", estimator, tuple(ESTIMATORS))
    check_choice("precision", precision, PRECISIONS)
    with torch.no_grad():
        out = run_padded(
            model,
            left,
            right,
            pad_to=pad_to,
            cast=autocast_dtype(precision),
            who=f"model {name!r}",
            ranks=(3, 4),
        )
    if out.dim() == 3:
        return out, None
    return ESTIMATORS[estimator](out, check_values=False), int(out.shape[1])
