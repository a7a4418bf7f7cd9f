"""Capture of the heads' logits inside an OpenStereo model, returned in its output (internal API).

OpenStereo models take one dict (``left``, ``right``, ...) and return one dict. Under
``DistributedDataParallel`` the input dict the model sees is a copy, so nothing may be passed
back through it: :func:`attach` adds a forward hook that puts the logits recorded during the
forward into the *output* dict under :data:`~midas_loss.openstereo.models.LOGITS_KEY` (training)
or, with ``estimator="dme"``, replaces ``disp_pred`` by the DME of the final volume
(evaluation). No OpenStereo file or parameter changes: state dicts stay upstream's.

The recording itself is :func:`midas_loss.adapters.capture_volumes` (the regression function
rebound in the model's module, ``F.softmax`` wrapped for the logits) or, for a regression
module built at construction (PSMNet's ``FasterSoftArgmin``), a forward pre-hook on that
module, which receives the logits.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Literal

import torch
from torch import Tensor, nn

from ..adapters import capture_volumes
from ..estimators import dme, soft_argmin
from .models import LOGITS_KEY, ModelSpec

__all__ = ["HeadRecorder", "SelfTestError", "attach", "self_test"]

When = Literal["grad", "always"]


class SelfTestError(RuntimeError):
    """The captured heads of a model are not those its spec describes (upstream changed)."""


def _submodule(model: nn.Module, path: str) -> nn.Module:
    obj: Any = model
    for part in path.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise SelfTestError(f"{type(model).__name__} has no submodule {path!r}")
    if not isinstance(obj, nn.Module):
        raise SelfTestError(f"{type(model).__name__}.{path} is not an nn.Module")
    return obj


class HeadRecorder:
    """Records the logits of every head of one model's forward, in call order.

    Args:
        model: The OpenStereo model (not a DDP wrapper).
        spec: Its :class:`~midas_loss.openstereo.models.ModelSpec`.
        when: ``"grad"``: record only with gradients enabled (training); ``"always"``: also
            under ``no_grad`` (evaluation with DME, ensemble members).
    """

    def __init__(self, model: nn.Module, spec: ModelSpec, *, when: When = "grad") -> None:
        self.spec = spec
        self.when = when
        self._records: list[Tensor] = []
        self._active = False
        self._handles: list[Any] = []
        self._capture = None
        if spec.source == "function":
            module = importlib.import_module(spec.module)
            self._capture = capture_volumes(
                model, module, spec.regression, kind="function", when=when, logits=True
            )
        else:
            head = _submodule(model, spec.regression)
            self._handles.append(model.register_forward_pre_hook(self._start))
            self._handles.append(head.register_forward_pre_hook(self._record_input))
            self._handles.append(model.register_forward_hook(self._stop))

    def _recording(self) -> bool:
        return self._active and (self.when == "always" or torch.is_grad_enabled())

    def _start(self, module: nn.Module, args: tuple[Any, ...]) -> None:
        self._records = []
        self._active = True

    def _stop(self, module: nn.Module, args: tuple[Any, ...], output: Any) -> None:
        self._active = False

    def _record_input(self, module: nn.Module, args: tuple[Any, ...]) -> None:
        if self._recording() and args and isinstance(args[0], Tensor):
            alpha = getattr(module, "alpha", 1.0)
            self._records.append(args[0] if alpha == 1.0 else args[0] * alpha)

    def logits(self) -> list[Tensor]:
        """The logits recorded in the last forward (empty if none), call order.

        Shape:
            - each: (B, D, H, W)
        """
        if self._capture is not None:
            return self._capture.logits() if self._capture.count() else []
        return list(self._records)

    def clear(self) -> None:
        """Drop the records."""
        if self._capture is not None:
            self._capture.clear()
        self._records = []

    def remove(self) -> None:
        """Undo the capture (module namespace and hooks)."""
        if self._capture is not None:
            self._capture.remove()
        for h in self._handles:
            h.remove()
        self._handles.clear()
        self._records = []


def attach(
    model: nn.Module, spec: ModelSpec, *, estimator: Literal["dme", "soft_argmin"] = "soft_argmin"
) -> HeadRecorder:
    """Capture ``model``'s heads and return them in its output.

    In training (gradients enabled) the output dict gains :data:`LOGITS_KEY`: the list of the
    heads' logits. In evaluation with ``estimator="dme"``, ``disp_pred`` is replaced by
    :func:`midas_loss.dme` of the final head's softmax (float32), shaped and typed like it.

    Returns:
        The :class:`HeadRecorder` (``remove()`` undoes everything).
    """
    recorder = HeadRecorder(model, spec, when="always" if estimator == "dme" else "grad")

    def output_hook(module: nn.Module, args: tuple[Any, ...], output: Any) -> Any:
        logits = recorder.logits()
        recorder.clear()
        if not logits or not isinstance(output, Mapping):
            return output
        out = dict(output)
        if module.training:
            out[LOGITS_KEY] = logits
        elif estimator == "dme" and "disp_pred" in out:
            ref = out["disp_pred"]
            prob = torch.softmax(logits[-1].float(), dim=1)
            est = dme(prob, check_values=False) * spec.scale
            out["disp_pred"] = est.reshape(ref.shape).to(ref.dtype)
        return out

    recorder._handles.append(model.register_forward_hook(output_hook))
    return recorder


def _heads_of(output: Mapping[str, Any], key: str) -> list[Tensor]:
    value = output.get(key)
    if isinstance(value, Tensor):
        return [value]
    return list(value) if isinstance(value, (list, tuple)) else []


def self_test(
    model: nn.Module,
    spec: ModelSpec,
    max_disp: int,
    size: tuple[int, int],
    device: torch.device | str,
    *,
    atol: float = 1e-3,
) -> list[tuple[int, ...]]:
    """One training forward on a random pair to check the captured heads (start-up test).

    Checks the number of heads, their shapes (B, D, H / scale, W / scale) with
    ``D = max_disp // scale``, and, for full-resolution heads, that each head's soft-argmin is
    the disparity the model returns for it (the head order). Buffers (BatchNorm statistics)
    and the train/eval mode are restored, so training starts from the same state.

    Returns:
        The shapes of the captured heads.

    Raises:
        SelfTestError: Another number of heads, another shape or another order; the message
            names the model, what was expected and what was found.
    """
    h, w = size
    gen = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, h, w, generator=gen)
    data = {"left": left.to(device), "right": torch.roll(left, -2, dims=3).to(device)}
    saved = [b.detach().clone() for b in model.buffers()]
    mode = model.training
    model.train()
    try:
        with torch.enable_grad():
            out = model(data)
    finally:
        with torch.no_grad():
            for b, s in zip(model.buffers(), saved, strict=True):
                b.copy_(s)
        model.train(mode)
    logits = list(out.get(LOGITS_KEY, [])) if isinstance(out, Mapping) else []
    d = spec.num_bins(max_disp)
    want = (1, d, h // spec.scale, w // spec.scale)
    shapes = [tuple(t.shape) for t in logits]
    if len(logits) != spec.heads or any(s != want for s in shapes):
        raise SelfTestError(
            f"{spec.name}: expected {spec.heads} captured heads of shape {want}, got "
            f"{len(logits)} of shapes {shapes}; OpenStereo's model differs from the pinned commit"
        )
    if spec.scale == 1:
        disps = _heads_of(out, spec.outputs)
        if len(disps) != spec.heads:
            raise SelfTestError(
                f"{spec.name}: expected {spec.heads} disparities under {spec.outputs!r}, got {len(disps)}"
            )
        for i, (lg, disp) in enumerate(zip(logits, disps, strict=True)):
            est = soft_argmin(torch.softmax(lg.detach().float(), 1), check_values=False)
            err = float((est - disp.detach().float().reshape(est.shape)).abs().max())
            if err > atol * d:
                raise SelfTestError(
                    f"{spec.name}: head {i} regresses to a disparity up to {err:.3g} away from "
                    f"output {spec.outputs}[{i}]; the heads are not in the expected order"
                )
    return shapes
