"""GwcNet (xy-guo/GwcNet) glue: capture, training adapter, ensemble member, CPU helper.

The regression is the free function ``disparity_regression(prob, maxdisp)`` looked up in
``models.gwcnet``. Heads (training): pred0..pred3, weights 0.5 / 0.5 / 0.7 / 1.0, mask
``0 < disp < maxdisp``. The model files are device-agnostic; ``main.py`` calls ``.cuda()``
unconditionally (the patch's ``--cpu`` flag calls :func:`cpu_compat`).
"""

from __future__ import annotations

import os
import types
from typing import Any

from torch import nn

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
from .heads import GWCNET_LAYOUT

__all__ = ["LAYOUT", "MODULE", "PINNED_COMMIT", "REGRESSION", "capture", "cpu_compat", "member", "setup"]

PINNED_COMMIT = "0987074f48b098c6e975a58ca5aacf233b0fb0eb"
LAYOUT = GWCNET_LAYOUT
MODULE = "models.gwcnet"
REGRESSION = "disparity_regression"
ENV = "MIDAS_GWCNET"


def _module(module: types.ModuleType | None) -> types.ModuleType:
    return resolve_module(module, MODULE, "GwcNet")


def capture(
    model: nn.Module, *, module: types.ModuleType | None = None, when: str = "grad", logits: bool = False
) -> VolumeCapture:
    """Record pred0..pred3 (call order = returned order) during ``model``'s forward."""
    return capture_volumes(model, _module(module), REGRESSION, when=when, logits=logits)  # type: ignore[arg-type]


def cpu_compat() -> _Undo:
    """Opt-in: run GwcNet's ``main.py`` on the CPU (``.cuda()`` becomes a no-op process-wide)."""
    return no_cuda()


def setup(model: nn.Module, args: Any, *, module: types.ModuleType | None = None) -> TrainingAdapter:
    """The :class:`TrainingAdapter` of a patched ``main.py`` from its parsed ``args``."""
    return TrainingAdapter(
        model, LAYOUT, _module(module), REGRESSION, "function",
        loss=args.loss, estimator=args.estimator, preset=getattr(args, "preset", "paper"),
        from_logits=getattr(args, "midas_logits", False),
    )


def member(
    checkpoint: str | os.PathLike[str] | None,
    *,
    repo: str | os.PathLike[str] | None = None,
    maxdisp: int = 192,
    model: str = "gwcnet-gc",
) -> nn.Module:
    """A pretrained GwcNet as an ensemble member for ``midas-loss generate``.

    Args:
        checkpoint: Upstream checkpoint (``{'model': ...}``, CPU, ``module.`` stripped); None
            keeps the random initialisation.
        repo: The GwcNet checkout (default: ``$MIDAS_GWCNET``).
        maxdisp: D of the checkpoint.
        model: ``"gwcnet-gc"`` (default, the variant of the released checkpoint and of
            ``scripts/sceneflow.sh``) or ``"gwcnet-g"``.

    Returns:
        A module mapping ImageNet-normalised (left, right) to (B, maxdisp, H, W).
    """
    mods = import_upstream(upstream_path(repo, ENV))
    names = {"gwcnet-g": "GwcNet_G", "gwcnet-gc": "GwcNet_GC"}
    if model not in names:
        raise ValueError(f"model: expected one of {', '.join(map(repr, names))}, got {model!r}")
    module = mods[MODULE]
    net = getattr(module, names[model])(maxdisp)
    if checkpoint is not None:
        net.load_state_dict(load_state_dict(checkpoint, "model"))
    return UpstreamMember(net, module, REGRESSION, "function", multiple=16)
