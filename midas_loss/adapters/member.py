"""An upstream network as an ensemble member of ``midas-loss generate`` (internal API)."""

from __future__ import annotations

import contextlib
import types
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Literal

import torch
from torch import Tensor, nn

from ..core.checks import check_choice, check_number
from ..offline.inference import pad_to_multiple
from .capture import VolumeCapture, capture_volumes

__all__ = ["MEMBER_COMPAT", "UpstreamMember"]

#: When a member's forward runs under its compatibility context: ``"never"``, ``"cpu"`` (CPU
#: input only; CUDA input runs with the input's device as the current CUDA device, for upstream
#: ``.cuda()`` calls) or ``"always"``.
MEMBER_COMPAT: tuple[str, ...] = ("never", "cpu", "always")
MemberCompat = Literal["never", "cpu", "always"]


class UpstreamMember(nn.Module):
    """An upstream network as an ensemble member: (left, right) -> final probability volume.

    Runs the wrapped network in eval mode and returns the volume its last regression call saw
    (recorded under ``no_grad``/``inference_mode`` too). Inputs are zero-padded at the top and
    on the right to a multiple of ``multiple`` (as the upstream test scripts do) and the volume
    is cropped back, so any image size works.

    Args:
        net: The upstream network.
        module: The model module its regression is looked up in.
        name: The regression's name in ``module``.
        kind: ``"class"`` or ``"function"`` (see
            :func:`~midas_loss.adapters.capture.capture_volumes`).
        multiple: Padding multiple.
        compat: Context to run the forward in (e.g. the repository's ``cpu_compat``).
        when: When ``compat`` applies (:data:`MEMBER_COMPAT`).

    Shape:
        - left, right: (B, 3, H, W), ImageNet-normalised like the upstream loaders
        - output: (B, maxdisp, H, W)
    """

    def __init__(
        self,
        net: nn.Module,
        module: types.ModuleType,
        name: str,
        kind: str,
        *,
        multiple: int,
        compat: Callable[[], AbstractContextManager[object]] | None = None,
        when: MemberCompat = "always",
    ) -> None:
        super().__init__()
        self.net = net.eval()
        self.module = module
        self.multiple = int(check_number("multiple", multiple, minimum=1, integer=True))
        self.when = check_choice("when", when, MEMBER_COMPAT)
        self._compat = compat
        self._capture: VolumeCapture = capture_volumes(
            self.net, module, name, kind=kind, when="always"  # type: ignore[arg-type]
        )

    def train(self, mode: bool = True) -> UpstreamMember:
        super().train(False)  # a member always runs in eval mode
        return self

    def _context(self, x: Tensor) -> AbstractContextManager[object]:
        if self._compat is None or self.when == "never":
            return contextlib.nullcontext()
        if self.when == "cpu" and x.is_cuda:
            return torch.cuda.device(x.device)
        return self._compat()

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        h, w = left.shape[-2:]
        left, top, _ = pad_to_multiple(left, self.multiple)
        right, _, _ = pad_to_multiple(right, self.multiple)
        with self._context(left):
            self.net(left, right)
        vol = self._capture.volumes()[-1]
        self._capture.clear()
        return vol[:, :, top : top + h, :w]

    def extra_repr(self) -> str:
        return f"multiple={self.multiple}"
