"""The target ``MIDAS.TARGET`` names, and where a training batch gets it (internal API).

``MIDAS.TARGET`` picks a member of the package's target family
(:func:`midas_loss.build_target`), and the loss follows from the target's kind
(:func:`midas_loss.loss_for_target`), never from its name:

* ``midas`` (default): :class:`midas_loss.MidasTarget` with ``MIDAS.PRESET``, mode parameters
  read from ``MIDAS.CACHE_DIR`` or built by the ``MIDAS.ONLINE_ENSEMBLE`` members in the
  training step; trained with :class:`midas_loss.MixtureLaplacianCE`.
* ``adl``: :class:`midas_loss.ADLTarget` (Xu et al.'s adaptive multi-modal ground truth),
  built in the loss from the label of the crop the student sees, like the ADL release (no
  cache, no ensemble); trained with ``MixtureLaplacianCE(normalize=False)``, the release's
  weights (divided by ``max(sum, 1)``).
* ``kd``, ``average``, ``entropy``, ``confidence``: :class:`midas_loss.DistillationTarget`,
  dense distributions (B, D, h, w) of the ``MIDAS.ONLINE_ENSEMBLE`` members, built in the
  training step (about 0.4 GB per SceneFlow image in float32: no cache); trained with
  :class:`midas_loss.DistributionCE`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from ..family import build_target, loss_for_target, target_kind, uses_members
from .config import MidasConfig

__all__ = ["LabelTargets", "target_module", "target_note"]


def target_module(config: MidasConfig, max_disp: int) -> nn.Module:
    """The target construction of ``config`` (``MIDAS.TARGET`` with its settings) for
    ``MODEL.MAX_DISP`` bins."""
    kwargs: dict[str, Any]
    if config.target == "midas":
        kwargs = {"preset": config.preset}
    elif config.distillation:  # each method takes its own option only
        kwargs = {"kd": {"member": config.distill_member}, "entropy": {"temperature": config.distill_temperature},
                  "confidence": {"label_scale": config.distill_label_scale}}.get(config.target, {})
    else:  # adl: from the label alone, so D comes from the config
        kwargs = {"num_bins": int(max_disp)}
    return build_target(config.target, **kwargs)


class LabelTargets:
    """The target of a batch built from its label alone (a target that runs no member: ADL),
    in the loss, from the crop the student sees.

    Args:
        target: The construction (``uses_members(target)`` False).

    Shape:
        - input_data["disp"]: (B, h, w) or (B, 1, h, w)
        - output: the target's, e.g. (B, K, 3, h, w) for ADL
    """

    def __init__(self, target: nn.Module) -> None:
        if uses_members(target):
            raise ValueError(
                f"target: expected a construction from the label alone (uses_members False), got "
                f"{type(target).__name__}, which needs the members"
            )
        self.target = target

    def __call__(self, input_data: Mapping[str, Any]) -> Tensor:
        disp = input_data["disp"].float()
        if disp.dim() == 4:
            disp = disp.squeeze(1)
        return self.target(None, disp)


def target_note(config: MidasConfig, max_disp: int) -> str | None:
    """The start-up log line of a baseline target for ``MODEL.MAX_DISP`` bins: what it is,
    where it is built and the loss it trains with (None for ``midas``, whose targets the
    other lines describe)."""
    if config.target == "midas":
        return None
    target = target_module(config, max_disp)
    loss = loss_for_target(target, int(max_disp))
    name = type(loss).__name__ + ("(normalize=False)" if getattr(loss, "normalize", True) is False else "")
    if uses_members(target):
        where = f"from the members of {config.online_ensemble} in the training step"
        if target_kind(target) == "dense":
            where = "dense (B, D, h, w), " + where
    else:
        where = "from each crop's label in the loss (no cache, no ensemble)"
    return f"MIDAS.TARGET {config.target}: {type(target).__name__} {where}, trained with {name}"
