"""Adapters for the upstream PSMNet, GwcNet and PCWNet training loops.

* :mod:`~midas_loss.adapters.capture`: record the probability volumes of a network's heads by
  rebinding its regression in the model's module namespace (no model file is edited).
* :mod:`~midas_loss.adapters.heads`: head layouts (pairing, weights) and the loss that replaces
  the smooth-L1 with :class:`~midas_loss.MixtureLaplacianCE` / :class:`~midas_loss.LaplacianCE`
  (or, for the paper's baselines, the loss of their target, :func:`~midas_loss.loss_for_target`);
  :mod:`~midas_loss.adapters.loss`: :class:`AdapterLoss`, which reads the capture and computes
  each ``nn.DataParallel`` replica's part on its own device.
* :mod:`~midas_loss.adapters.repositories`: one table of per-repository constants (pinned
  commit, model module, regression, head layout, CPU quirks, start-up checks) and the one
  implementation of the glue (``setup`` for patched training scripts, ``check_args`` and
  ``check_cache`` before their first step, ``member`` for ``midas-loss generate --ensemble`` and
  ``midas-loss evaluate --model``, opt-in ``cpu_compat``); :mod:`~midas_loss.adapters.psmnet`,
  :mod:`~midas_loss.adapters.gwcnet`, :mod:`~midas_loss.adapters.pcwnet` bind one entry each.
* :mod:`~midas_loss.adapters.keys` (one cache for the three layouts of a SceneFlow copy),
  :mod:`~midas_loss.adapters.cachecheck` and :mod:`~midas_loss.adapters.startup` (refusals
  before the first step), :mod:`~midas_loss.adapters.data` (cached targets in the upstream
  loaders), :mod:`~midas_loss.adapters.online` (``--midas-online``: targets built in the
  training step), :mod:`~midas_loss.adapters.baselines` (the target of each ``--loss``: MIDAS,
  ADL from the label, the members' dense distillation targets), :mod:`~midas_loss.adapters.training`, :mod:`~midas_loss.adapters.member`,
  :mod:`~midas_loss.adapters.upstream`, :mod:`~midas_loss.adapters.compat`: the pieces.
* ``python -m midas_loss.adapters apply|revert|status {psmnet,gwcnet,pcwnet} PATH``: the patches
  shipped as ``midas_loss/adapters/patches`` (from the source tree's top-level ``adapters/``
  folder; see ``adapters/README.md``); ``check NAME PATH --midas-cache DIR``: the start-up cache
  check alone.

The library never imports this package.
"""

from __future__ import annotations

from .capture import VolumeCapture, capture_volumes
from .data import collate, load_crop, online_sample, target_file
from .heads import (
    GWCNET_LAYOUT,
    LAYOUTS,
    PCWNET_LAYOUT,
    PSMNET_LAYOUT,
    HeadLayout,
    adapter_loss,
    check_pairing,
    pair_volumes,
)
from .loss import AdapterLoss, replica_loss

__all__ = [
    "GWCNET_LAYOUT",
    "LAYOUTS",
    "PCWNET_LAYOUT",
    "PSMNET_LAYOUT",
    "AdapterLoss",
    "HeadLayout",
    "VolumeCapture",
    "adapter_loss",
    "capture_volumes",
    "check_pairing",
    "collate",
    "load_crop",
    "online_sample",
    "pair_volumes",
    "replica_loss",
    "target_file",
]
