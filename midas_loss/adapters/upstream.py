"""Importing an upstream checkout's ``models`` package and its checkpoints (internal API).

Used by the per-repository glue (:mod:`~midas_loss.adapters.repositories`); public within the
adapters so that tests and user code can load upstream code the same way.
"""

from __future__ import annotations

import importlib
import os
import pickle
import sys
import threading
import types
from collections.abc import Mapping

import torch
from torch import Tensor, nn

__all__ = [
    "CHECKPOINT_KEYS",
    "import_upstream",
    "load_checkpoint",
    "load_state_dict",
    "load_weights",
    "resolve_module",
    "upstream_path",
]


def upstream_path(repo: str | os.PathLike[str] | None, env: str) -> str:
    """The checkout folder: ``repo``, else the environment variable ``env``.

    Raises:
        ValueError: Neither is given, or the folder has no ``models`` package.
    """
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


#: Entries of an upstream checkpoint that hold the weights: PSMNet's scripts save
#: ``{"epoch", "state_dict", "train_loss"}``, GwcNet's and PCWNet's ``{"epoch", "model", "optimizer"}``.
CHECKPOINT_KEYS: tuple[str, ...] = ("state_dict", "model")


def _convert_hint(path: str, key: str) -> str:
    keys = tuple(dict.fromkeys((key, *CHECKPOINT_KEYS)))
    return (
        "if you trust the file, convert it once (this unpickles it with weights_only=False): python -c "
        f"\"import torch; c = torch.load({path!r}, map_location='cpu', weights_only=False); "
        f"k = next((k for k in {keys!r} if k in c), None); "
        f"torch.save({{k: c[k]}} if k else c, {path + '.converted'!r})\""
    )


def load_checkpoint(checkpoint: str | os.PathLike[str], key: str = "model") -> object:
    """``torch.load(checkpoint, map_location="cpu", weights_only=True)`` with errors that say what to do.

    Zip files (the format of torch >= 1.6) and the legacy pickle format (``torch.save`` before 1.6,
    or with ``_use_new_zipfile_serialization=False``) load; safe loading refuses the ``.tar``
    container of the first torch releases and files holding objects other than tensors,
    containers and numbers.

    Args:
        checkpoint: The file.
        key: The entry named in the conversion command of the error messages.

    Raises:
        ValueError: No such file; a file safe loading refuses (the message gives the one-line
            conversion for trusted files); not a torch file, or a truncated one.
    """
    path = os.fspath(checkpoint)
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint: expected a file, got {path!r}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()] or [repr(e)]
        reason = next((ln for ln in lines if "Unsupported global" in ln or "Unsupported class" in ln), None)
        if reason is None:  # e.g. "Unsupported operand": not a pickle torch wrote
            detail = next((ln for ln in lines if "Unsupported" in ln), lines[0])
            raise ValueError(f"checkpoint: {path!r} is not a torch checkpoint ({detail})") from e
        raise ValueError(
            f"checkpoint: torch.load(weights_only=True) refuses {path!r} ({reason}); {_convert_hint(path, key)}"
        ) from e
    except (RuntimeError, EOFError) as e:
        if "legacy .tar format" not in str(e):
            first = (str(e).strip().splitlines() or [repr(e)])[0]
            raise ValueError(f"checkpoint: torch.load cannot read {path!r} ({e.__class__.__name__}: {first})") from e
        raise ValueError(
            f"checkpoint: {path!r} is in the legacy .tar container of the first torch releases, which "
            f"torch.load(weights_only=True) cannot read; {_convert_hint(path, key)}"
        ) from e


def load_state_dict(
    checkpoint: str | os.PathLike[str], key: str, *, weights_only: bool = True
) -> dict[str, Tensor]:
    """Load an upstream checkpoint on the CPU and strip ``DataParallel``'s ``module.`` prefixes.

    Args:
        checkpoint: The file (``.tar`` / ``.ckpt``): what the upstream (and the patched) training
            scripts save, or a state dict itself.
        key: Entry holding the weights (``"state_dict"`` for PSMNet, ``"model"`` for
            GwcNet/PCWNet); the other :data:`CHECKPOINT_KEYS` are tried next.
        weights_only: Safe loading (:func:`load_checkpoint`); False unpickles anything (only
            for trusted files).

    Raises:
        ValueError: The file cannot be loaded (see :func:`load_checkpoint`), or holds no state
            dict (the message lists the keys found).
    """
    path = os.fspath(checkpoint)
    if weights_only:
        data = load_checkpoint(path, key)
    else:
        data = torch.load(path, map_location="cpu", weights_only=False)
    return _state_dict(data, path, key)[0]


def _no_state_dict(path: str, key: str) -> str:
    others = " nor ".join(repr(k) for k in CHECKPOINT_KEYS if k != key)
    return f"checkpoint: {path!r} holds no state dict under {key!r} (nor {others}) and is not one itself"


def _state_dict(data: object, path: str, key: str) -> tuple[dict[str, Tensor], bool]:
    """(the weights of a loaded checkpoint without ``module.`` prefixes, whether ``data`` is
    itself the state dict)."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{_no_state_dict(path, key)}: found a {type(data).__name__}")
    found = next((k for k in (key, *CHECKPOINT_KEYS) if k in data), None)
    if found is not None:
        data = data[found]
        if not isinstance(data, Mapping):
            raise ValueError(f"checkpoint: expected a state dict under {found!r} in {path!r}, found a {type(data).__name__}")
    elif not data or not all(isinstance(v, Tensor) for v in data.values()):
        keys = ", ".join(repr(k) for k in data) or "none"
        raise ValueError(f"{_no_state_dict(path, key)}: found the keys {keys}")
    weights = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in data.items()}
    return weights, found is None


def load_weights(net: nn.Module, checkpoint: str | os.PathLike[str], key: str, title: str) -> None:
    """:func:`load_state_dict` into ``net`` (strict), naming what does not fit.

    Raises:
        ValueError: As :func:`load_state_dict`, or the weights do not fit ``net`` (missing and
            unexpected keys, mismatched shapes).
    """
    path = os.fspath(checkpoint)
    weights, bare = _state_dict(load_checkpoint(path, key), path, key)
    own = net.state_dict()
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    shapes = [
        f"{k} {tuple(weights[k].shape)} vs {tuple(v.shape)}"
        for k, v in own.items()
        if k in weights and isinstance(weights[k], Tensor) and weights[k].shape != v.shape
    ]
    problems = [
        f"{len(items)} {what} ({', '.join(items[:3])}{', ...' if len(items) > 3 else ''})"
        for what, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", shapes))
        if items
    ]
    if problems and bare and not set(weights) & set(own):
        keys = ", ".join(map(repr, weights))
        raise ValueError(f"{_no_state_dict(path, key)}: found the keys {keys}, none of them weights of this {title} network")
    if problems:
        raise ValueError(
            f"checkpoint: the weights in {os.fspath(checkpoint)!r} do not fit this {title} network: "
            f"{'; '.join(problems)} (wrong model= or maxdisp=?)"
        )
    net.load_state_dict(weights)


def resolve_module(module: types.ModuleType | None, name: str, repo: str) -> types.ModuleType:
    """The given upstream model module, or the imported ``sys.modules[name]``.

    Raises:
        ValueError: ``module`` is None and ``name`` is not imported.
    """
    if module is not None:
        return module
    mod = sys.modules.get(name)
    if mod is None:
        raise ValueError(f"module: {name!r} is not imported; import the {repo} models first")
    return mod
