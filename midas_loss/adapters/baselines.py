"""The target each ``--loss`` of a patched ``main.py`` trains on: MIDAS and the paper's
baselines (internal API).

* ``--loss midas``: MIDAS's target, cached (``--midas-cache``) or built by the frozen members in
  the training step (``--midas-online``), trained with ``MixtureLaplacianCE`` (``--preset``).
* ``--loss adl``: ADL's adaptive multi-modal target (:class:`~midas_loss.ADLTarget` with the
  release's settings and D = ``--maxdisp``), built from each crop's label in the loss, as the
  ADL release builds it: no cache, no ensemble. Trained with
  ``MixtureLaplacianCE(normalize=False)`` (:func:`~midas_loss.loss_for_target`): the release's
  target sums to 0.8 where no other label of the window clusters with the centre.
* ``--loss distill --distill-method M``: the members' distributions fused by
  :class:`~midas_loss.DistillationTarget` (``method=M``), a dense target (B, D, H, W) the members
  of ``--midas-online`` build in the training step, trained with
  :class:`~midas_loss.DistributionCE`. A dense target holds D values per pixel
  (:func:`dense_target_bytes`: 398 MB in float32 for one 540 x 960 SceneFlow image at
  D = 192), so no cache holds them: the online path is the only one.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ..distillation import DISTILLATION_METHODS
from ..family import build_target, target_kind

__all__ = [
    "BASELINE_KINDS",
    "DISTILLATION_METHODS",
    "ONLINE_LOSSES",
    "TARGET_LOSSES",
    "baseline_target",
    "dense_target_bytes",
    "label_target",
    "loss_target",
]

#: The ``--loss`` values that train on a target (the others: ``smoothl1``, ``laplacian``).
TARGET_LOSSES: tuple[str, ...] = ("midas", "adl", "distill")
#: The ``--loss`` values whose target the members of ``--midas-online`` can build.
ONLINE_LOSSES: tuple[str, ...] = ("midas", "distill")
#: The kind of target (:func:`~midas_loss.target_kind`) each baseline loss trains on.
BASELINE_KINDS: dict[str, str] = {"adl": "params", "distill": "dense"}


def dense_target_bytes(num_bins: int, height: int = 540, width: int = 960) -> int:
    """Bytes of one image's dense float32 target (D x H x W values; SceneFlow's size by default)."""
    return 4 * int(num_bins) * int(height) * int(width)


def loss_target(args: Any) -> nn.Module | None:
    """The target module of the parsed arguments of a patched ``main.py``.

    Args:
        args: ``loss``; ``preset`` (``"midas"``), ``maxdisp`` (``"adl"``), ``distill_method``
            (``"distill"``).

    Returns:
        ``MidasTarget(preset=--preset)``, ``ADLTarget(num_bins=--maxdisp)``,
        ``DistillationTarget(method=--distill-method)``, or None (``smoothl1``, ``laplacian``).

    Raises:
        ValueError: ``--loss distill`` without a known ``--distill-method``.
    """
    loss = args.loss
    if loss == "midas":
        return build_target("midas", preset=getattr(args, "preset", None) or "paper")
    if loss == "adl":
        return build_target("adl", num_bins=int(args.maxdisp))
    if loss == "distill":
        method = getattr(args, "distill_method", None)
        if method not in DISTILLATION_METHODS:
            raise ValueError(
                f"--distill-method: expected one of {', '.join(DISTILLATION_METHODS)} with --loss distill, "
                f"got {method!r}"
            )
        return build_target(method)
    return None


def baseline_target(loss: str, module: nn.Module | None, num_bins: int) -> nn.Module:
    """The module that shapes the target of ``loss="adl"`` or ``loss="distill"``: ``module``,
    checked against the loss, or the default one (``ADLTarget(num_bins=num_bins)``, the
    release's settings; ``DistillationTarget()``: every method trains through the same
    :class:`~midas_loss.DistributionCE`, so only its kind matters to the loss).

    Raises:
        ValueError: ``loss`` is not a baseline, or ``module`` builds another kind of target
            (``"adl"``: parameters from the label alone; ``"distill"``: dense).
    """
    if loss not in BASELINE_KINDS:
        raise ValueError(f"loss: expected one of {', '.join(map(repr, BASELINE_KINDS))}, got {loss!r}")
    if module is None:
        return build_target("adl", num_bins=num_bins) if loss == "adl" else build_target("average")
    kind, members = target_kind(module), bool(getattr(module, "uses_members", True))
    if kind != BASELINE_KINDS[loss] or (loss == "adl" and members):
        want = (
            "parameters built from the label alone (ADLTarget)" if loss == "adl"
            else "dense targets (DistillationTarget)"
        )
        got = f"{kind} targets" + (" from the members" if members else " from the label")
        raise ValueError(f"target_module: loss={loss!r} trains on {want}, got {type(module).__name__} ({got})")
    return module


def label_target(module: nn.Module, disp: Tensor, num_bins: int) -> Tensor:
    """The target a label-only module (ADL) builds from the crops' label, without gradient, on
    ``disp``'s device (invalid labels get empty slots, see :class:`~midas_loss.ADLTarget`).

    Raises:
        ValueError: The module was built for another number of bins than the student's.

    Shape:
        - disp: (B, H, W)
        - output: (B, K, 3, H, W)
    """
    held = getattr(module, "num_bins", None)
    if held is not None and int(held) != int(num_bins):
        raise ValueError(
            f"target_module: expected a target of the student's D = {num_bins} bins, got "
            f"{type(module).__name__}(num_bins={held})"
        )
    with torch.no_grad():
        return module(None, disp, num_bins=int(num_bins))
