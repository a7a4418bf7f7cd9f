"""Opt-in CPU compatibility for upstream code (internal API).

:func:`no_cuda` makes ``.cuda()`` a no-op; :func:`warp` is a device-agnostic version of PCWNet's
``warp`` (which builds its grid with ``x.get_device()``, -1 on the CPU). Both are undone through
the :class:`Undo` handle the per-repository ``cpu_compat`` returns.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Undo", "no_cuda", "warp", "warp_with"]


class Undo:
    """Handle returned by the compatibility helpers; ``undo()`` restores what they changed.

    Also a context manager (``with`` undoes on exit).
    """

    def __init__(self) -> None:
        self._saved: list[tuple[Any, str, Any]] = []

    def set(self, obj: Any, name: str, value: Any) -> None:
        """Set ``obj.<name>`` to ``value``, remembering the old value."""
        self._saved.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    def undo(self) -> None:
        """Restore every attribute set through this handle (last set, first restored)."""
        while self._saved:
            obj, name, old = self._saved.pop()
            setattr(obj, name, old)

    def __enter__(self) -> Undo:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.undo()


def _tensor_stays(self: Tensor, *args: Any, **kwargs: Any) -> Tensor:
    return self


def _module_stays(self: nn.Module, *args: Any, **kwargs: Any) -> nn.Module:
    return self


def no_cuda(undo: Undo | None = None) -> Undo:
    """Make ``Tensor.cuda()`` and ``Module.cuda()`` return their object unchanged (on the CPU).

    For running upstream code that calls ``.cuda()`` unconditionally on a machine without a
    GPU. Opt-in and process-wide; ``.undo()`` (or a ``with`` block) restores them.

    Args:
        undo: Handle to record the change in (None: a new one).
    """
    undo = Undo() if undo is None else undo
    undo.set(torch.Tensor, "cuda", _tensor_stays)
    undo.set(nn.Module, "cuda", _module_stays)
    return undo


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


def warp_with(align_corners: bool) -> Any:
    """:func:`warp` with the upstream signature ``warp(x, disp)`` and a fixed ``align_corners``."""

    def device_agnostic_warp(x: Tensor, disp: Tensor) -> Tensor:
        return warp(x, disp, align_corners=align_corners)

    return device_agnostic_warp
