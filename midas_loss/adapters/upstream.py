"""Importing an upstream checkout's ``models`` package and its checkpoints (internal API).

Used by the per-repository glue (:mod:`~midas_loss.adapters.repositories`); public within the
adapters so that tests and user code can load upstream code the same way.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading
import types
from collections.abc import Mapping

import torch
from torch import Tensor

__all__ = ["import_upstream", "load_state_dict", "resolve_module", "upstream_path"]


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

    Raises:
        ValueError: The file holds no state dict.
    """
    data = torch.load(os.fspath(checkpoint), map_location="cpu", weights_only=weights_only)
    if isinstance(data, Mapping) and key in data and isinstance(data[key], Mapping):
        data = data[key]
    if not isinstance(data, Mapping):
        raise ValueError(f"checkpoint: {os.fspath(checkpoint)!r} holds no state dict under {key!r}")
    return {
        (k[len("module."):] if k.startswith("module.") else k): v for k, v in data.items()
    }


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
