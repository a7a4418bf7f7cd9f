"""Glue shared by the per-repository adapters (private)."""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
import threading
import types
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import default_collate

from ..core.checks import check_choice, check_number
from ..estimators import dme
from ..io.cache import CACHE_SUFFIX, load_target
from ..io.filelist import cache_path_for
from .capture import VolumeCapture, capture_volumes
from .heads import AdapterLoss, HeadLayout

__all__: list[str] = []

ESTIMATORS: tuple[str, ...] = ("soft_argmin", "dme")
TARGET_KEY = "midas_target"

# --------------------------------------------------------------------------- upstream import


def upstream_path(repo: str | os.PathLike[str] | None, env: str) -> str:
    """The checkout folder: ``repo``, else the environment variable ``env``."""
    path = os.fspath(repo) if repo is not None else os.environ.get(env)
    if not path:
        raise ValueError(f"repo: expected the path of an upstream checkout (or set {env}), got None")
    if not os.path.isdir(os.path.join(path, "models")):
        raise ValueError(f"repo: {path!r} has no 'models' folder; expected an upstream checkout")
    return os.path.abspath(path)


_IMPORT_LOCK = threading.Lock()
_IMPORTED: dict[str, dict[str, types.ModuleType]] = {}


def import_upstream(path: str, package: str = "models") -> dict[str, types.ModuleType]:
    """Import ``package`` (and its submodules) from the checkout at ``path`` in isolation.

    The three upstream repositories all call their package ``models``; the modules are imported
    with ``path`` first on ``sys.path`` and then taken out of ``sys.modules`` again (whatever
    was there before is put back), so members of several repositories can live in one process.
    Returns ``{module name: module}``; cached per path.
    """
    with _IMPORT_LOCK:
        if path in _IMPORTED:
            return _IMPORTED[path]
        prefix = package + "."
        saved = {k: v for k, v in sys.modules.items() if k == package or k.startswith(prefix)}
        for k in saved:
            del sys.modules[k]
        sys.path.insert(0, path)
        try:
            importlib.import_module(package)
            mods = {
                k: v for k, v in sys.modules.items() if k == package or k.startswith(prefix)
            }
        finally:
            sys.path.remove(path)
            for k in [k for k in sys.modules if k == package or k.startswith(prefix)]:
                del sys.modules[k]
            sys.modules.update(saved)
        _IMPORTED[path] = mods
        return mods


def load_state_dict(
    checkpoint: str | os.PathLike[str], key: str, *, weights_only: bool = True
) -> dict[str, Tensor]:
    """Load an upstream checkpoint on the CPU and strip ``DataParallel``'s ``module.`` prefixes.

    Args:
        checkpoint: The file (``.tar`` / ``.ckpt``).
        key: Entry holding the weights (``"state_dict"`` for PSMNet, ``"model"`` for
            GwcNet/PCWNet); a file that is itself a state dict is used as it is.
        weights_only: Passed to ``torch.load`` (safe loading; upstream files only hold tensors
            and numbers).
    """
    data = torch.load(os.fspath(checkpoint), map_location="cpu", weights_only=weights_only)
    if isinstance(data, Mapping) and key in data and isinstance(data[key], Mapping):
        data = data[key]
    if not isinstance(data, Mapping):
        raise ValueError(f"checkpoint: {os.fspath(checkpoint)!r} holds no state dict under {key!r}")
    return {
        (k[len("module."):] if k.startswith("module.") else k): v for k, v in data.items()
    }


# --------------------------------------------------------------------------- CPU compatibility


class _Undo:
    """Handle returned by the compatibility helpers; ``undo()`` restores what they changed."""

    def __init__(self) -> None:
        self._saved: list[tuple[Any, str, Any]] = []

    def set(self, obj: Any, name: str, value: Any) -> None:
        self._saved.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    def undo(self) -> None:
        while self._saved:
            obj, name, old = self._saved.pop()
            setattr(obj, name, old)

    def __enter__(self) -> _Undo:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.undo()


def _tensor_stays(self: Tensor, *args: Any, **kwargs: Any) -> Tensor:
    return self


def _module_stays(self: nn.Module, *args: Any, **kwargs: Any) -> nn.Module:
    return self


def no_cuda() -> _Undo:
    """Make ``Tensor.cuda()`` and ``Module.cuda()`` return their object unchanged (on the CPU).

    For running upstream code that calls ``.cuda()`` unconditionally on a machine without a
    GPU. Opt-in and process-wide; ``.undo()`` (or a ``with`` block) restores them.
    """
    undo = _Undo()
    undo.set(torch.Tensor, "cuda", _tensor_stays)
    undo.set(nn.Module, "cuda", _module_stays)
    return undo


# --------------------------------------------------------------------------- members


class UpstreamMember(nn.Module):
    """An upstream network as an ensemble member: (left, right) -> final probability volume.

    Runs the wrapped network in eval mode and returns the volume its last regression call saw
    (recorded under ``no_grad``/``inference_mode`` too). Inputs are zero-padded at the top and
    on the right to a multiple of ``multiple`` (as the upstream test scripts do) and the volume
    is cropped back, so any image size works.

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
        compat: Callable[[], _Undo] | None = None,
    ) -> None:
        super().__init__()
        self.net = net.eval()
        self.multiple = int(check_number("multiple", multiple, minimum=1, integer=True))
        self._compat = compat
        self._capture: VolumeCapture = capture_volumes(
            self.net, module, name, kind=kind, when="always"  # type: ignore[arg-type]
        )

    def train(self, mode: bool = True) -> UpstreamMember:
        super().train(False)  # a member always runs in eval mode
        return self

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        h, w = left.shape[-2:]
        top = -h % self.multiple
        rgt = -w % self.multiple
        if top or rgt:
            left = F.pad(left, (0, rgt, top, 0))
            right = F.pad(right, (0, rgt, top, 0))
        ctx = self._compat() if self._compat is not None else contextlib.nullcontext()
        with ctx:
            self.net(left, right)
        vol = self._capture.volumes()[-1]
        self._capture.clear()
        return vol[:, :, top : top + h, :w]

    def extra_repr(self) -> str:
        return f"multiple={self.multiple}"


# --------------------------------------------------------------------------- training


class TrainingAdapter:
    """What a patched upstream training script holds: the capture, the loss and the estimator.

    Args:
        model: The network as the script uses it (the ``DataParallel`` wrapper if any).
        layout: Its :class:`~midas_loss.adapters.heads.HeadLayout`.
        module, name, kind: Where its regression is looked up (see
            :func:`~midas_loss.adapters.capture.capture_volumes`).
        loss: ``"smoothl1"`` (nothing to do), ``"midas"`` or ``"laplacian"``.
        estimator: ``"soft_argmin"`` (upstream) or ``"dme"`` for evaluation.
        preset, scale, residual, from_logits, verify: as in
            :class:`~midas_loss.adapters.heads.AdapterLoss`.
    """

    def __init__(
        self,
        model: nn.Module,
        layout: HeadLayout,
        module: types.ModuleType,
        name: str,
        kind: str,
        *,
        loss: str = "midas",
        estimator: str = "soft_argmin",
        preset: str = "paper",
        scale: float = 0.8,
        residual: bool = True,
        from_logits: bool = False,
        verify: bool = False,
    ) -> None:
        check_choice("loss", loss, ("smoothl1", "midas", "laplacian"))
        check_choice("estimator", estimator, ESTIMATORS)
        self.layout = layout
        self.loss_name = loss
        self.estimator = estimator
        self.capture = capture_volumes(
            model, module, name, kind=kind,  # type: ignore[arg-type]
            when="always" if estimator == "dme" else "grad", logits=from_logits,
        )
        self.head = (
            AdapterLoss(
                layout, self.capture, loss=loss, from_logits=from_logits,  # type: ignore[arg-type]
                preset=preset, scale=scale, residual=residual, verify=verify,
            )
            if loss != "smoothl1"
            else None
        )

    def loss(
        self,
        outputs: Sequence[Tensor],
        disp: Tensor,
        mask: Tensor | None,
        target: Tensor | None = None,
    ) -> Tensor:
        """The loss of the last forward (then the records are dropped)."""
        if self.head is None:
            raise RuntimeError("loss: this adapter was set up with loss='smoothl1'")
        if target is not None:
            target = target.to(disp.device, non_blocking=True)
        try:
            return self.head(outputs, disp, mask, target)
        finally:
            self.capture.clear()

    def estimate(self, disp_est: Tensor) -> Tensor:
        """The final disparity of the last forward from the chosen estimator, shaped like
        ``disp_est`` (the upstream soft-argmin output it replaces)."""
        if self.estimator == "soft_argmin":
            return disp_est
        vol = self.capture.volumes()[-1]
        self.capture.clear()
        est = dme(vol, check_values=False)
        return est.reshape(disp_est.shape).to(disp_est.device, disp_est.dtype)

    def remove(self) -> None:
        """Undo the capture."""
        self.capture.remove()


# --------------------------------------------------------------------------- datasets


def target_file(cache: str | os.PathLike[str], disp_path: str, root: str = "") -> str:
    """Cache file of a disparity file: ``disp_path`` relative to ``root`` (the file list's
    root, the ``--datapath``), mirrored under ``cache`` with the ``.npz`` suffix, as
    ``midas-loss generate --root ROOT --out CACHE`` writes it."""
    rel = disp_path
    if root:
        r, d = os.path.abspath(root), os.path.abspath(disp_path)
        if os.path.commonpath([r, d]) == r:
            rel = os.path.relpath(d, r)
    return cache_path_for(cache, rel, CACHE_SUFFIX)


def load_crop(
    cache: str | os.PathLike[str],
    disp_path: str,
    *,
    root: str = "",
    top: int,
    left: int,
    height: int,
    width: int,
) -> Tensor:
    """Mode parameters of a training crop: the cached target of ``disp_path`` cut to the
    window the images and disparity were cut to (image row order, like the upstream readers'
    flipped PFMs).

    Shape:
        - output: (K, 3, height, width)
    """
    return load_target(target_file(cache, disp_path, root), crop=(top, left, height, width))


def _pad_slots(targets: list[Tensor]) -> list[Tensor]:
    k = max(int(t.shape[0]) for t in targets)
    out = []
    for t in targets:
        if t.shape[0] < k:
            empty = torch.zeros((k - t.shape[0], *t.shape[1:]), dtype=t.dtype)
            empty[:, 2] = 1.0  # an empty slot is (0, 0, 1)
            t = torch.cat((t, empty), 0)
        out.append(t)
    return out


def collate(batch: list[Any]) -> Any:
    """``default_collate`` after padding the samples' targets to one number of slots K.

    Samples are tuples whose 4th item is the target (PSMNet) or dicts with a ``"midas_target"``
    entry (GwcNet, PCWNet); samples without a target are collated as they are.
    """
    if batch and isinstance(batch[0], Mapping) and TARGET_KEY in batch[0]:
        padded = _pad_slots([s[TARGET_KEY] for s in batch])
        batch = [{**s, TARGET_KEY: t} for s, t in zip(batch, padded, strict=True)]
    elif batch and isinstance(batch[0], tuple) and len(batch[0]) == 4:
        padded = _pad_slots([s[3] for s in batch])
        batch = [(*s[:3], t) for s, t in zip(batch, padded, strict=True)]
    return default_collate(batch)


@contextlib.contextmanager
def rebound(module: types.ModuleType, name: str, value: Any) -> Iterator[None]:
    """Temporarily rebind ``module.<name>``."""
    old = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, old)


def resolve_module(module: types.ModuleType | None, name: str, repo: str) -> types.ModuleType:
    """The given upstream model module, or the imported ``sys.modules[name]``."""
    if module is not None:
        return module
    mod = sys.modules.get(name)
    if mod is None:
        raise ValueError(f"module: {name!r} is not imported; import the {repo} models first")
    return mod
