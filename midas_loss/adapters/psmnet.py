"""PSMNet (JiaRenChang/PSMNet) glue: capture, training adapter, ensemble member, CPU helper.

PSMNet builds its regression inline, ``disparityregression(self.maxdisp)(prob)``, with the
class imported into ``models/stackhourglass.py`` from ``models/submodule.py`` (whose constructor
calls ``.cuda()``). ``models/__init__.py`` re-exports the *class* ``PSMNet`` under the name
``stackhourglass``, so the module is taken from ``sys.modules["models.stackhourglass"]``.

Heads (training): pred1, pred2, pred3, weights 0.5 / 0.7 / 1.0, mask ``disp < maxdisp``.
Disparity convention: PSMNet's mask admits ``disp <= 0``; the MIDAS / Laplacian losses also
require ``0 < disp < D`` (see :mod:`midas_loss.losses`).

Notes for users: the SPP module pools the 1/4-resolution features with a 64x64 window followed by
BatchNorm, so training inputs must be at least 256x512 at batch 1. The upstream CPU path
(``--no-cuda``) cannot run as released (``.cuda()`` in the cost volume and regression, and
``disp_true`` unbound); the patch's ``--cpu`` flag calls :func:`cpu_compat`.
"""

from __future__ import annotations

import os
import types
from typing import Any

import torch
from torch import Tensor, nn

from ._common import (
    TrainingAdapter,
    UpstreamMember,
    _Undo,
    import_upstream,
    load_state_dict,
    no_cuda,
    resolve_module,
    upstream_path,
)
from .capture import VolumeCapture, capture_volumes
from .heads import PSMNET_LAYOUT

__all__ = ["LAYOUT", "MODULE", "PINNED_COMMIT", "REGRESSION", "capture", "cpu_compat", "member", "setup"]

PINNED_COMMIT = "87ac9093afbf6545c093bd9d26c5ffd66e49a7b8"
LAYOUT = PSMNET_LAYOUT
MODULE = "models.stackhourglass"
REGRESSION = "disparityregression"
ENV = "MIDAS_PSMNET"


def _module(module: types.ModuleType | None) -> types.ModuleType:
    return resolve_module(module, MODULE, "PSMNet")


def capture(
    model: nn.Module, *, module: types.ModuleType | None = None, when: str = "grad", logits: bool = False
) -> VolumeCapture:
    """Record pred1, pred2, pred3 (call order = returned order) during ``model``'s forward."""
    return capture_volumes(
        model, _module(module), REGRESSION, kind="class", when=when, logits=logits  # type: ignore[arg-type]
    )


def cpu_compat() -> _Undo:
    """Opt-in: run PSMNet on the CPU (``.cuda()`` becomes a no-op process-wide). Returns the
    handle whose ``undo()`` restores it."""
    return no_cuda()


def setup(model: nn.Module, args: Any, *, module: types.ModuleType | None = None) -> TrainingAdapter:
    """The :class:`TrainingAdapter` of a patched ``main.py`` from its parsed ``args``
    (``loss``, ``estimator``, ``preset``, ``midas_logits``)."""
    return TrainingAdapter(
        model, LAYOUT, _module(module), REGRESSION, "class",
        loss=args.loss, estimator=args.estimator, preset=getattr(args, "preset", "paper"),
        from_logits=getattr(args, "midas_logits", False),
    )


def member(
    checkpoint: str | os.PathLike[str] | None,
    *,
    repo: str | os.PathLike[str] | None = None,
    maxdisp: int = 192,
) -> nn.Module:
    """A pretrained PSMNet (stacked hourglass) as an ensemble member for ``midas-loss generate``.

    Args:
        checkpoint: Upstream checkpoint (``{'state_dict': ...}``, loaded on the CPU with
            ``module.`` prefixes stripped); None keeps the random initialisation.
        repo: The PSMNet checkout (default: ``$MIDAS_PSMNET``).
        maxdisp: D of the checkpoint (192 for the released ones).

    Returns:
        A module mapping ImageNet-normalised (left, right) to the final probability volume
        (B, maxdisp, H, W); on the CPU its forward runs under :func:`cpu_compat`.
    """
    mods = import_upstream(upstream_path(repo, ENV))
    module = mods[MODULE]
    net = module.PSMNet(maxdisp)
    if checkpoint is not None:
        net.load_state_dict(load_state_dict(checkpoint, "state_dict"))
    return _Member(net, module, REGRESSION, "class", multiple=16, compat=no_cuda)


class _Member(UpstreamMember):
    """PSMNet's ``.cuda()`` calls go to the current CUDA device: run on the input's device, and
    under :func:`cpu_compat` for CPU input."""

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        if left.is_cuda:
            compat, self._compat = self._compat, None
            try:
                with torch.cuda.device(left.device):
                    return super().forward(left, right)
            finally:
                self._compat = compat
        return super().forward(left, right)
