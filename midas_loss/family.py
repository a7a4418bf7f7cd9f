"""The target family: every ground-truth model of the paper's Tables 3-5, chosen by name once.

Two kinds, and everything downstream is chosen by the kind, never by the method's name:

* ``"params"``: mode parameters (B, K, 3, H, W), trained with
  :class:`~midas_loss.MixtureLaplacianCE`: :class:`~midas_loss.MidasTarget` (``"midas"``) and
  :class:`~midas_loss.ADLTarget` (``"adl"``, from the label alone, rendered with
  ``normalize=False`` like its release);
* ``"dense"``: distributions (B, D, H, W), trained with :class:`~midas_loss.DistributionCE`:
  :class:`~midas_loss.DistillationTarget` (``"kd"``, ``"average"``, ``"entropy"``,
  ``"confidence"``).

Every member is an ``nn.Module`` called as ``target(member_probs, disp)`` with the attributes
``output_kind`` (``"params"`` or ``"dense"``), ``uses_members`` (False: the volumes are not
needed, only D; :class:`~midas_loss.OnlineTarget` then runs no member) and ``normalize`` (how its
parameters are rendered), and a ``hparams`` dict (what shapes its target, recorded with caches).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

from torch import nn

from .adl import ADLTarget
from .core.checks import check_choice
from .distillation import DISTILLATION_METHODS, DistillationTarget
from .distribution_ce import DistributionCE
from .losses import MixtureLaplacianCE
from .target import MidasTarget

__all__ = ["TARGET_NAMES", "TargetKind", "TargetName", "build_target", "loss_for_target", "target_kind", "uses_members"]

TargetName = Literal["midas", "adl", "kd", "average", "entropy", "confidence"]
TargetKind = Literal["params", "dense"]
#: The names :func:`build_target` takes: MIDAS, ADL (Table 3) and the distillation methods (Table 4).
TARGET_NAMES: tuple[str, ...] = ("midas", "adl", *DISTILLATION_METHODS)


def build_target(name: TargetName, **kwargs: Any) -> nn.Module:
    """The family member called ``name``, built with ``kwargs``.

    ``"midas"``: ``MidasTarget(**kwargs)``; ``"adl"``: ``ADLTarget(**kwargs)``; a distillation
    method: ``DistillationTarget(method=name, **kwargs)``.

    Raises:
        ValueError: An unknown name (the message lists :data:`TARGET_NAMES`), or an option the
            member refuses.
        TypeError: An option the member does not take.
    """
    check_choice("name", name, TARGET_NAMES)
    if name == "midas":
        return MidasTarget(**kwargs)
    if name == "adl":
        return ADLTarget(**kwargs)
    return DistillationTarget(name, **kwargs)  # type: ignore[arg-type]


def _attribute(target: nn.Module, name: str) -> Any:
    if not isinstance(target, nn.Module):
        raise TypeError(f"target: expected a target module (MidasTarget, ADLTarget, DistillationTarget, ...), got {type(target).__name__}")
    if not hasattr(target, name):
        raise TypeError(
            f"target: expected a member of the target family with an {name!r} attribute, got {type(target).__name__}"
        )
    return getattr(target, name)


def target_kind(target: nn.Module) -> TargetKind:
    """``"params"`` (mode parameters (B, K, 3, H, W)) or ``"dense"`` ((B, D, H, W))."""
    kind = _attribute(target, "output_kind")
    return check_choice("target.output_kind", kind, ("params", "dense"))  # type: ignore[return-value]


def uses_members(target: nn.Module) -> bool:
    """Whether the target reads the members' volumes (False for ADL, which reads the label only)."""
    return bool(_attribute(target, "uses_members"))


def loss_for_target(
    target: nn.Module,
    num_bins: int,
    *,
    weights: Sequence[float] | None = None,
    from_logits: bool = False,
    reduction: str = "mean",
    preset: str = "paper",
) -> nn.Module:
    """The loss that trains on ``target``'s output, chosen by its kind.

    ``"params"``: ``MixtureLaplacianCE(num_bins, ..., preset=preset, normalize=target.normalize)``;
    ``"dense"``: ``DistributionCE(num_bins, ...)`` (``preset`` must then be ``"paper"``).

    Raises:
        ValueError: ``preset="official"`` with a dense target or with one rendered with
            ``normalize=False`` (ADL), which the official rule does not cover.
    """
    kind = target_kind(target)
    if kind == "dense":
        if preset != "paper":
            raise ValueError(f"preset: expected 'paper' for a dense target ({type(target).__name__}), got {preset!r}")
        return DistributionCE(num_bins, weights=weights, from_logits=from_logits, reduction=reduction)
    normalize = bool(_attribute(target, "normalize"))
    if not normalize and preset != "paper":
        raise ValueError(f"preset: expected 'paper' for {type(target).__name__} (rendered with normalize=False), got {preset!r}")
    return MixtureLaplacianCE(
        num_bins, weights=weights, from_logits=from_logits, reduction=reduction, preset=preset, normalize=normalize
    )
