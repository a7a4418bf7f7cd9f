"""The loss that replaces an OpenStereo model's ``get_loss`` when the config has ``MIDAS:``
(internal API).

``total = sum_h w_h CE_h + kept + 0 * sum(replaced outputs)``:

* ``CE_h``: the cross-entropy of head ``h``'s logits (``log_softmax``) against the batch's
  target, by the loss of the target's kind (:func:`midas_loss.loss_for_target`:
  :class:`midas_loss.MixtureLaplacianCE` for mode parameters, with the target's
  ``normalize``; :class:`midas_loss.DistributionCE` for dense targets). The target is the
  cached one, the one the members build from the batch (``MIDAS.ONLINE_ENSEMBLE``,
  :mod:`midas_loss.openstereo.online`) or the one built from the batch's label
  (``MIDAS.TARGET: adl``, :mod:`midas_loss.openstereo.targets`). On upstream's mask
  ``0 < disp < MAX_DISP`` (and the preset's rule), in float32 with autocast off, whatever
  AMP does to the forward: no NaN from a float16 ``log`` or ``softmax``. IGEV's
  quarter-resolution head is compared with the target brought to its grid by
  :func:`midas_loss.downsample_target` (bins summed in groups of 4, 4 x 4 pixel blocks
  averaged; mode parameters rendered with the target's ``normalize`` first), a dense
  distribution whatever the target's kind, so with :class:`midas_loss.DistributionCE`.
* ``kept``: the upstream terms of the outputs that have no volume (IGEV's GRU iterations),
  computed by upstream's own ``get_loss`` with the replaced outputs set to the ground truth,
  which makes their smooth-L1 terms exactly 0.
* the zero-weighted sum keeps every layer that only fed a replaced output (IGEV's
  upsampling of the initial disparity) in the graph, so that DDP with
  ``FIND_UNUSED_PARAMETERS: false`` sees every parameter used; their gradients are zero.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from ..distribution_ce import DistributionCE
from ..family import loss_for_target, target_kind
from ..mixture import downsample_target, render_mixture
from .config import MidasConfig
from .models import LOGITS_KEY, ModelSpec
from .targets import LabelTargets, target_module

__all__ = ["TARGET_KEY", "MidasLoss"]

#: Key of the cached target (B, K, 3, H, W) in a training batch.
TARGET_KEY = "midas_target"

UpstreamLoss = Callable[[Mapping[str, Any], Mapping[str, Any]], tuple[Tensor, dict[str, Any]]]


def _replace(value: Any, gt: Tensor) -> Any:
    if isinstance(value, Tensor):
        return gt.reshape(value.shape).to(value.dtype)
    if isinstance(value, (list, tuple)):
        return type(value)(_replace(v, gt) for v in value)
    return value


def _tensors(value: Any) -> list[Tensor]:
    if isinstance(value, Tensor):
        return [value]
    if isinstance(value, (list, tuple)):
        return [t for v in value for t in _tensors(v)]
    return []


class MidasLoss:
    """``get_loss(model_preds, input_data) -> (loss, tb_info)`` of a model trained with MIDAS.

    Args:
        spec: The model's spec.
        config: The ``MIDAS:`` section.
        max_disp: ``MODEL.MAX_DISP``.
        upstream: The model's own ``get_loss`` (called for the kept terms only).
        online: With ``MIDAS.ONLINE_ENSEMBLE``, what builds the batch's target from the batch
            (:class:`midas_loss.openstereo.online.OnlineTargets`, whose ``target`` is then the
            construction); None: the target comes with the batch, read from the cache, or
            (``MIDAS.TARGET: adl``) is built here from the batch's label.

    Attributes:
        target: The target construction (``MIDAS.TARGET``).
        criterion: The loss of its kind over the heads (:func:`midas_loss.loss_for_target`;
            :class:`midas_loss.DistributionCE` for coarse heads, whose target is downsampled).

    Shape:
        - model_preds[LOGITS_KEY]: list of (B, D, H, W), D = max_disp // scale
        - input_data["disp"]: (B, H, W); input_data[TARGET_KEY] (cache): (B, K, 3, H, W)
    """

    def __init__(
        self,
        spec: ModelSpec,
        config: MidasConfig,
        max_disp: int,
        upstream: UpstreamLoss,
        online: Callable[[Mapping[str, Any]], Tensor] | None = None,
    ) -> None:
        weights = config.head_weights if config.head_weights is not None else spec.weights
        if len(weights) != spec.heads:
            raise ValueError(
                f"MIDAS.HEAD_WEIGHTS: expected {spec.heads} weights for {spec.name} "
                f"(one per captured head), got {len(weights)}"
            )
        if spec.scale != 1 and config.preset != "paper":
            raise ValueError(
                f"MIDAS.PRESET: {spec.name} is supervised at 1/{spec.scale} resolution, which "
                f"only the 'paper' preset supports, got {config.preset!r}"
            )
        if spec.scale != 1 and max_disp % spec.scale:
            raise ValueError(
                f"MODEL.MAX_DISP: expected a multiple of {spec.scale} for {spec.name}, got {max_disp}"
            )
        self.spec = spec
        self.config = config
        self.max_disp = int(max_disp)
        self.weights = tuple(float(w) for w in weights)
        self.upstream = upstream
        self.online = online
        if config.online and online is None:
            raise ValueError(
                f"online: expected the builder of MIDAS.ONLINE_ENSEMBLE's targets, got None "
                f"({config.online_ensemble!r} is set)"
            )
        built_by = None if online is None else getattr(online, "target", None)
        self.target: nn.Module = built_by if isinstance(built_by, nn.Module) else target_module(config, max_disp)
        self.label = None if config.source != "label" else LabelTargets(self.target)
        if spec.scale == 1:
            self.criterion: nn.Module = loss_for_target(
                self.target, self.max_disp, weights=self.weights, from_logits=True, preset=config.preset
            )
        else:  # the target reaches the coarse heads dense (downsample_target), whatever its kind
            self.criterion = DistributionCE(spec.num_bins(self.max_disp), weights=self.weights, from_logits=True)

    def _target(self, target: Tensor, mask: Tensor) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """(target, disp-or-None, mask-or-None) at the heads' resolution."""
        if self.spec.scale == 1:
            return target, None, mask
        s = self.spec.scale
        if target_kind(self.target) == "params" and not bool(getattr(self.target, "normalize", True)):
            target = render_mixture(target, self.max_disp, normalize=False)  # the weights as the loss reads them
        coarse = downsample_target(target, self.max_disp, bin_group=s, pool=s, valid_mask=mask)
        return coarse, None, None

    def _built(self, input_data: Mapping[str, Any]) -> Tensor:
        """The batch's target: from the members, from the label, or read from the cache."""
        if self.online is not None:
            return self.online(input_data)
        if self.label is not None:
            return self.label(input_data)
        if TARGET_KEY not in input_data:
            raise KeyError(
                f"input_data: expected the cached target under {TARGET_KEY!r}; the training "
                "data set must be the MIDAS one (started through midas_loss.openstereo.train)"
            )
        return input_data[TARGET_KEY]

    def __call__(
        self, model_preds: Mapping[str, Any], input_data: Mapping[str, Any]
    ) -> tuple[Tensor, dict[str, Any]]:
        logits = model_preds.get(LOGITS_KEY)
        if not isinstance(logits, (list, tuple)) or len(logits) != self.spec.heads:
            got = "none" if logits is None else str(len(logits))
            raise RuntimeError(
                f"{self.spec.name}: expected {self.spec.heads} captured heads in the output "
                f"under {LOGITS_KEY!r}, got {got}; was the forward run with gradients enabled?"
            )
        disp = input_data["disp"]
        device = logits[0].device
        with torch.autocast(device_type=device.type, enabled=False):
            gt = disp.float()
            mask = (gt < self.max_disp) & (gt > 0)
            target, tdisp, tmask = self._target(self._built(input_data).to(device).float(), mask)
            if self.spec.scale == 1:
                tdisp = gt
            ce = self.criterion([lg.float() for lg in logits], target, tdisp, tmask)
            total = ce
            info: dict[str, Any] = {}
            if self.spec.kept_terms:
                preds = dict(model_preds)
                preds.pop(LOGITS_KEY)
                preds[self.spec.outputs] = _replace(preds[self.spec.outputs], gt)
                kept, info = self.upstream(preds, input_data)
                total = total + kept.float()
            replaced = _tensors(model_preds.get(self.spec.outputs))
            if replaced:
                zero = sum(torch.nan_to_num(t.float(), 0.0, 0.0, 0.0).sum() for t in replaced)
                total = total + 0.0 * zero
        info = dict(info)
        info["scalar/train/loss_midas"] = float(ce.detach())
        info["scalar/train/loss_disp"] = float(total.detach())
        return total, info
