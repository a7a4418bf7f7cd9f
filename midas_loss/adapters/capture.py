"""Capture the probability volumes of an upstream stereo network without editing its files.

PSMNet, GwcNet and PCWNet turn every supervised head's cost into a probability volume
(B, D, H, W) with ``softmax`` and regress a disparity from it; in training they return only the
disparities. :func:`capture_volumes` rebinds the regression name (a class built inline, or a free
function) in the model's *module namespace* with a recording wrapper that returns exactly what
the original returns, so every volume passed to it is kept in call order. Optionally the
``softmax`` call site is wrapped too (the module's ``F`` is rebound to a proxy of
``torch.nn.functional``), so the pre-softmax logits of each recorded volume are kept as well.

Recording rules:

* Records are cleared by a forward pre-hook on the module given to :func:`capture_volumes`
  and only taken while that module's forward runs (a second model sharing the namespace does
  not pollute them), and, with ``when="grad"`` (the default), only while gradients are enabled
  (evaluation under ``torch.no_grad`` records nothing and keeps no memory).
* ``nn.DataParallel`` runs one replica per GPU in threads. Records are keyed by the device of
  the recorded tensor: :meth:`VolumeCapture.replicas` gives each device's records where they
  are (the adapters' loss and DME run per replica, see :mod:`~midas_loss.adapters.loss`), and
  :meth:`VolumeCapture.volumes` concatenates them along the batch dimension in device order
  (what ``DataParallel`` does with its outputs), on the first device. Pass the *outermost*
  module (the ``DataParallel`` wrapper) so that clearing happens once per forward in the main
  thread. Recommended for several GPUs: ``DistributedDataParallel``, one process per GPU, where
  no threads are involved.
"""

from __future__ import annotations

import threading
import types
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.checks import check_choice

__all__ = ["RegressionKind", "VolumeCapture", "capture_volumes"]

RegressionKind = Literal["function", "class"]
_WHEN = ("grad", "always")


def _device_key(t: Tensor) -> tuple[str, int]:
    """Key of the replica that produced ``t``: (device type, index). Tests replace it to
    simulate several devices on CPU."""
    d = t.device
    return d.type, -1 if d.index is None else d.index


class _SoftmaxProxy(types.ModuleType):
    """Stands in for ``torch.nn.functional`` in a model module: ``softmax`` remembers its input
    (the logits) for the output it returns; every other attribute is the real one."""

    def __init__(self, capture: VolumeCapture, real: types.ModuleType) -> None:
        super().__init__(real.__name__)
        self._capture = capture
        self._real = real

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)

    def softmax(self, input: Tensor, *args: Any, **kwargs: Any) -> Tensor:
        out = self._real.softmax(input, *args, **kwargs)
        self._capture._remember_logits(out, input)
        return out


class VolumeCapture:
    """Recorder of the volumes passed to a model's disparity regression.

    Created by :func:`capture_volumes`; use :meth:`volumes` (and :meth:`logits`) after a forward,
    :meth:`remove` to restore the module namespace and drop the hooks. Also a context manager.

    Attributes:
        module: The model module whose namespace was rebound.
        name: The rebound name.
    """

    def __init__(self, module: types.ModuleType, name: str, when: str, logits: bool) -> None:
        self.module = module
        self.name = name
        self.when = when
        self.keep_logits = logits
        self._lock = threading.Lock()
        self._records: dict[tuple[str, int], list[Tensor]] = {}
        self._logits: dict[tuple[str, int], list[Tensor | None]] = {}
        self._pending: dict[int, tuple[Tensor, Tensor]] = {}
        self._active = 0
        self._saved: dict[str, Any] = {}
        self._handles: list[Any] = []

    # ------------------------------------------------------------------ recording
    def _recording(self) -> bool:
        return self._active > 0 and (self.when == "always" or torch.is_grad_enabled())

    def _remember_logits(self, prob: Tensor, logits: Tensor) -> None:
        if self._recording():
            with self._lock:
                self._pending[id(prob)] = (prob, logits)

    def _record(self, volume: Tensor) -> None:
        if not self._recording():
            return
        key = _device_key(volume)
        with self._lock:
            pair = self._pending.pop(id(volume), None)
            logit = pair[1] if pair is not None and pair[0] is volume else None
            self._records.setdefault(key, []).append(volume)
            self._logits.setdefault(key, []).append(logit)

    def clear(self, key: tuple[str, int] | None = None) -> None:
        """Drop the records (of one device key, or all)."""
        with self._lock:
            if key is None:
                self._records.clear()
                self._logits.clear()
            else:
                self._records.pop(key, None)
                self._logits.pop(key, None)
            self._pending.clear()

    def _pre_hook(self, module: nn.Module, args: tuple[Any, ...]) -> None:
        if getattr(module, "_is_replica", False):  # a DataParallel replica copied the hook
            first = next((a for a in args if isinstance(a, Tensor)), None)
            if first is not None:
                self.clear(_device_key(first))
        else:
            self.clear()
        with self._lock:
            self._active += 1

    def _post_hook(self, module: nn.Module, args: tuple[Any, ...], output: Any) -> None:
        with self._lock:
            self._active = max(self._active - 1, 0)
            self._pending.clear()

    # ------------------------------------------------------------------ reading
    def count(self) -> int:
        """Number of volumes recorded per device in the last forward (0 if none)."""
        with self._lock:
            counts = {len(v) for v in self._records.values()}
        return max(counts) if counts else 0

    def _per_device(
        self, table: dict[tuple[str, int], list[Any]], what: str
    ) -> list[tuple[tuple[str, int], list[Tensor]]]:
        with self._lock:
            keys = sorted(table)
            per_key = [list(table[k]) for k in keys]
        if not per_key:
            raise RuntimeError(
                f"{what}: nothing was recorded; run the model's forward with gradients enabled "
                "(or capture with when='always') after capture_volumes()"
            )
        n = len(per_key[0])
        for k, recs in zip(keys, per_key, strict=True):
            if len(recs) != n:
                raise RuntimeError(
                    f"{what}: device {k} recorded {len(recs)} volumes but device {keys[0]} "
                    f"recorded {n}; the replicas disagree"
                )
            for i, r in enumerate(recs):
                if r is None:
                    raise RuntimeError(
                        f"{what}: head {i} has no logits (its volume did not come straight from "
                        "F.softmax in the model module); capture without logits=True"
                    )
        return list(zip(keys, per_key, strict=True))

    def _gather(self, table: dict[tuple[str, int], list[Any]], what: str) -> list[Tensor]:
        per_key = [recs for _, recs in self._per_device(table, what)]
        out: list[Tensor] = []
        for i in range(len(per_key[0])):
            parts = [recs[i] for recs in per_key]
            dev = parts[0].device
            out.append(parts[0] if len(parts) == 1 else torch.cat([p.to(dev) for p in parts], 0))
        return out

    def replicas(self, logits: bool = False) -> list[tuple[tuple[str, int], list[Tensor]]]:
        """The records of each device, in device order, without moving them.

        What a loss computed per ``nn.DataParallel`` replica reads: each replica's volumes stay
        on its device (:meth:`volumes` concatenates them on the first one).

        Args:
            logits: The pre-softmax logits (needs ``logits=True``) instead of the volumes.

        Returns:
            ``[(device key, [volume of each head in call order]), ...]``; one entry without
            ``DataParallel``.

        Shape:
            - each volume: (B_r, D, H, W), B_r the replica's share of the batch
        """
        if logits:
            if not self.keep_logits:
                raise RuntimeError("logits: capture_volumes() was called without logits=True")
            return self._per_device(self._logits, "logits")
        return self._per_device(self._records, "volumes")

    def volumes(self) -> list[Tensor]:
        """The recorded probability volumes, in regression call order.

        Returns:
            One tensor per call of the regression; with several devices the per-device
            records concatenated along the batch in device order, on the first device.

        Shape:
            - each: (B, D, H, W)
        """
        return self._gather(self._records, "volumes")

    def logits(self) -> list[Tensor]:
        """The pre-softmax logits of :meth:`volumes` (needs ``logits=True``), same order."""
        if not self.keep_logits:
            raise RuntimeError("logits: capture_volumes() was called without logits=True")
        return self._gather(self._logits, "logits")

    # ------------------------------------------------------------------ lifetime
    def remove(self) -> None:
        """Restore the module namespace and remove the hooks (idempotent)."""
        for name, value in self._saved.items():
            setattr(self.module, name, value)
        self._saved.clear()
        for h in self._handles:
            h.remove()
        self._handles.clear()
        self.clear()

    def __enter__(self) -> VolumeCapture:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.remove()


def _wrap_function(original: Callable[..., Any], capture: VolumeCapture) -> Callable[..., Any]:
    def recording_regression(x: Tensor, *args: Any, **kwargs: Any) -> Any:
        capture._record(x)
        return original(x, *args, **kwargs)

    recording_regression.__wrapped__ = original  # type: ignore[attr-defined]
    recording_regression.__name__ = getattr(original, "__name__", "regression")
    return recording_regression


def _wrap_class(original: type, capture: VolumeCapture) -> Callable[..., nn.Module]:
    class _Recording(nn.Module):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__()
            self.inner = original(*args, **kwargs)

        def forward(self, x: Tensor, *args: Any, **kwargs: Any) -> Any:
            capture._record(x)
            return self.inner(x, *args, **kwargs)

    _Recording.__name__ = _Recording.__qualname__ = "Recording" + original.__name__
    return _Recording


def capture_volumes(
    model: nn.Module,
    module: types.ModuleType,
    name: str,
    *,
    kind: RegressionKind = "function",
    when: Literal["grad", "always"] = "grad",
    logits: bool = False,
) -> VolumeCapture:
    """Record every volume passed to ``module.<name>`` during ``model``'s forward.

    Args:
        model: The module whose forward is watched (pass the outermost one, e.g. the
            ``nn.DataParallel`` wrapper).
        module: The Python module the model's forward looks the regression up in, e.g.
            ``sys.modules["models.gwcnet"]``.
        name: The regression's name there (``"disparity_regression"``,
            ``"disparityregression"``).
        kind: ``"function"`` (called as ``name(volume, ...)``) or ``"class"`` (built inline and
            called, ``name(maxdisp)(volume)``).
        when: ``"grad"``: record only while gradients are enabled (training); ``"always"``: also
            under ``no_grad`` / ``inference_mode`` (evaluation, ensemble members).
        logits: Also keep the pre-softmax logits, by wrapping the module's ``F.softmax``.

    Returns:
        The :class:`VolumeCapture`.

    Raises:
        TypeError: ``model`` is not an ``nn.Module`` or ``module`` not a module.
        ValueError: ``module`` has no callable ``name``, or ``kind``/``when`` are unknown.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model: expected an nn.Module, got {type(model).__name__}")
    if not isinstance(module, types.ModuleType):
        raise TypeError(f"module: expected a Python module, got {type(module).__name__}")
    check_choice("kind", kind, ("function", "class"))
    check_choice("when", when, _WHEN)
    original = getattr(module, name, None)
    if not callable(original):
        raise ValueError(f"name: module {module.__name__!r} has no callable {name!r}")
    if kind == "class" and not isinstance(original, type):
        raise ValueError(f"kind: {module.__name__}.{name} is not a class, use kind='function'")
    cap = VolumeCapture(module, name, when, bool(logits))
    cap._saved[name] = original
    wrapper = _wrap_class(original, cap) if kind == "class" else _wrap_function(original, cap)
    setattr(module, name, wrapper)
    if logits:
        real_f = getattr(module, "F", F)
        if not isinstance(real_f, types.ModuleType):
            cap.remove()
            raise ValueError(f"logits: module {module.__name__!r} has no 'F' module to wrap")
        cap._saved["F"] = real_f
        module.F = _SoftmaxProxy(cap, real_f)
    cap._handles.append(model.register_forward_pre_hook(cap._pre_hook))
    cap._handles.append(model.register_forward_hook(cap._post_hook))
    return cap


def reorder(items: Sequence[Tensor], order: Sequence[int]) -> list[Tensor]:
    """``[items[i] for i in order]`` with a length check (private helper for the heads)."""
    if len(items) != len(order):
        raise ValueError(f"volumes: expected {len(order)} recorded volumes, got {len(items)}")
    return [items[i] for i in order]
