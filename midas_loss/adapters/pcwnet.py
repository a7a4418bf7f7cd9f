"""PCWNet (gallenszl/PCWNet) glue: capture, head pairing, ensemble member, CPU helpers.

The regression is ``disparity_regression(prob, maxdisp)`` in ``models.pwcnet``. In training the
forward regresses pred0, pred1, pred2, pred3, combine but returns
``[pred0, combine, pred1, pred2, pred3, disp_finetune]`` (weights 0.5/0.5/0.5/0.7/1.0/1.3);
:data:`LAYOUT` pairs the volumes with the returned outputs. ``disp_finetune`` is a residual
refinement without a volume and keeps its smooth-L1 term (weight 1.3) unless dropped.
Mask ``0 < disp < maxdisp``.

CPU and compatibility notes:

* ``warp`` (``models/submodule.py``) builds its grid with ``x.get_device()``, which is -1 on
  the CPU; :func:`cpu_compat` rebinds ``warp`` in ``models.pwcnet`` to :func:`warp`, a
  device-agnostic equivalent, and makes ``.cuda()`` a no-op.
* ``warp`` normalises grid coordinates by ``W - 1`` but calls ``grid_sample`` without
  ``align_corners``: written for PyTorch < 1.3, whose default was ``align_corners=True``. Since
  1.3 the default is ``False``, half a pixel off; the released checkpoints were trained with
  the old behaviour, so :func:`member` takes ``align_corners=True`` to restore it.
* The dataset sets ``flags.writeable`` on ``np.asarray`` of a PIL image, which numpy 2 refuses;
  the patch copies the array when it is read-only (same values).
"""

from __future__ import annotations

import contextlib
import os
import types
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F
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
from .heads import PCWNET_LAYOUT

__all__ = [
    "LAYOUT",
    "MODULE",
    "PINNED_COMMIT",
    "REGRESSION",
    "capture",
    "cpu_compat",
    "member",
    "setup",
    "warp",
]

PINNED_COMMIT = "b404b4e3e5e850781ee78c7733881b3b06cffecc"
LAYOUT = PCWNET_LAYOUT
MODULE = "models.pwcnet"
REGRESSION = "disparity_regression"
ENV = "MIDAS_PCWNET"


def warp(x: Tensor, disp: Tensor, *, align_corners: bool = False) -> Tensor:
    """Warp ``x`` (right features) to the left view by ``disp``, on any device.

    The sampling position of pixel (r, c) is (r, c - disp); coordinates are normalised by
    ``W - 1`` and ``H - 1`` (as PCWNet does) and sampled bilinearly with zero padding; pixels
    whose footprint leaves the image (a warped all-ones image below 0.999) are zeroed.
    ``align_corners=False`` reproduces the upstream call on PyTorch >= 1.3, ``True`` the
    behaviour it was written for.

    Shape:
        - x: (B, C, H, W)
        - disp: (B, 1, H, W)
        - output: (B, C, H, W)
    """
    b, _, h, w = x.shape
    xs = torch.arange(0, w, device=x.device).view(1, 1, 1, w).expand(b, 1, h, w).float()
    ys = torch.arange(0, h, device=x.device).view(1, 1, h, 1).expand(b, 1, h, w).float()
    gx = 2.0 * (xs - disp) / max(w - 1, 1) - 1.0
    gy = 2.0 * ys / max(h - 1, 1) - 1.0
    grid = torch.cat((gx, gy), 1).permute(0, 2, 3, 1)
    out = F.grid_sample(x, grid, align_corners=align_corners)
    with torch.no_grad():
        ones = torch.ones(x.shape, device=x.device, dtype=x.dtype)
        keep = F.grid_sample(ones, grid, align_corners=align_corners) >= 0.999
    return out * keep.to(out.dtype)


def _module(module: types.ModuleType | None) -> types.ModuleType:
    return resolve_module(module, MODULE, "PCWNet")


def capture(
    model: nn.Module, *, module: types.ModuleType | None = None, when: str = "grad", logits: bool = False
) -> VolumeCapture:
    """Record the five volumes (order pred0, pred1, pred2, pred3, combine) of ``model``'s
    forward; :func:`~midas_loss.adapters.heads.pair_volumes` with :data:`LAYOUT` reorders them."""
    return capture_volumes(model, _module(module), REGRESSION, when=when, logits=logits)  # type: ignore[arg-type]


def _warp_for(align_corners: bool) -> Any:
    def device_agnostic_warp(x: Tensor, disp: Tensor) -> Tensor:
        return warp(x, disp, align_corners=align_corners)

    return device_agnostic_warp


def cpu_compat(*, module: types.ModuleType | None = None, align_corners: bool = False) -> _Undo:
    """Opt-in: run PCWNet on the CPU: ``.cuda()`` becomes a no-op and ``warp`` in
    ``models.pwcnet`` is rebound to :func:`warp`. Returns the handle whose ``undo()`` restores
    both."""
    undo = no_cuda()
    undo.set(_module(module), "warp", _warp_for(align_corners))
    return undo


def setup(model: nn.Module, args: Any, *, module: types.ModuleType | None = None) -> TrainingAdapter:
    """The :class:`TrainingAdapter` of a patched ``main.py`` from its parsed ``args``
    (``midas_no_finetune`` drops the smooth-L1 term of ``disp_finetune``)."""
    return TrainingAdapter(
        model, LAYOUT, _module(module), REGRESSION, "function",
        loss=args.loss, estimator=args.estimator, preset=getattr(args, "preset", "paper"),
        from_logits=getattr(args, "midas_logits", False),
        residual=not getattr(args, "midas_no_finetune", False),
    )


class _Member(UpstreamMember):
    def __init__(self, net: nn.Module, module: types.ModuleType, align_corners: bool) -> None:
        self._module = module
        self._align = align_corners
        super().__init__(net, module, REGRESSION, "function", multiple=32, compat=self._compat_ctx)

    @contextlib.contextmanager
    def _compat_ctx(self) -> Iterator[None]:  # type: ignore[override]
        old = self._module.warp
        self._module.warp = _warp_for(self._align)
        undo = no_cuda()
        try:
            yield
        finally:
            undo.undo()
            self._module.warp = old


def member(
    checkpoint: str | os.PathLike[str] | None,
    *,
    repo: str | os.PathLike[str] | None = None,
    maxdisp: int = 192,
    model: str = "gwcnet-gc",
    align_corners: bool = True,
) -> nn.Module:
    """A pretrained PCWNet as an ensemble member for ``midas-loss generate``.

    Args:
        checkpoint: Upstream checkpoint (``{'model': ...}``, CPU, ``module.`` stripped); None
            keeps the random initialisation.
        repo: The PCWNet checkout (default: ``$MIDAS_PCWNET``).
        maxdisp: D of the checkpoint.
        model: ``"gwcnet-gc"`` (default; the variant PCWNet's scripts train) or ``"gwcnet-g"``
            (PCWNet's own names; at the pinned commit ``gwcnet-g`` does not run: its combination
            module expects the concatenation volume's channels).
        align_corners: ``grid_sample`` corner alignment inside ``warp``; True (default)
            restores the pre-1.3 behaviour the released checkpoints were trained with, False
            matches the upstream code run on a current PyTorch.

    Returns:
        A module mapping ImageNet-normalised (left, right) to (B, maxdisp, H, W), the volume of
        pred3 (the refinement ``disp_finetune`` has none).
    """
    mods = import_upstream(upstream_path(repo, ENV))
    names = {"gwcnet-g": "PWCNet_G", "gwcnet-gc": "PWCNet_GC"}
    if model not in names:
        raise ValueError(f"model: expected one of {', '.join(map(repr, names))}, got {model!r}")
    module = mods[MODULE]
    net = getattr(module, names[model])(maxdisp)
    if checkpoint is not None:
        net.load_state_dict(load_state_dict(checkpoint, "model"))
    return _Member(net, module, bool(align_corners))
