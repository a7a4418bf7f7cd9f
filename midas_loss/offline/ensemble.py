"""Ensembles and models given on the command line or in code: specs, member checks, naming.

A spec is ``path/to/file.py:name`` or ``package.module:name``, where ``name`` is a callable
returning the members (called without arguments) or a sequence of members. ``midas-loss
generate --ensemble`` and ``midas-loss evaluate --model`` share this convention.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from torch import nn

__all__ = ["EnsembleLike", "load_ensemble", "load_models", "resolve_ensemble"]

#: What ``generate_targets`` accepts as its ensemble: a spec, the members, or a callable.
EnsembleLike = str | Sequence[nn.Module] | Callable[[], Sequence[nn.Module]]

_SPEC_FORMS = "'path/to/file.py:fn' or 'package.module:fn'"


def load_ensemble(spec: str) -> list[nn.Module]:
    """Resolve an ensemble spec to its list of members.

    Args:
        spec: ``path/to/file.py:name`` or ``package.module:name``; ``name`` is a callable
            returning the members (called without arguments) or a sequence of members.

    Returns:
        The members (``nn.Module``), in order.

    Raises:
        ValueError: Malformed spec, missing file/attribute, or no members.
        TypeError: Something other than ``nn.Module`` members.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"ensemble: expected {_SPEC_FORMS}, got {spec!r}")
    target, name = spec.rsplit(":", 1)
    if not target or not name.isidentifier():
        raise ValueError(f"ensemble: expected {_SPEC_FORMS}, got {spec!r}")
    if target.endswith(".py") or os.sep in target or "/" in target:
        path = os.path.abspath(target)
        if not os.path.isfile(path):
            raise ValueError(f"ensemble: file {target!r} of spec {spec!r} does not exist")
        mod_name = "_midas_loss_ensemble_" + str(abs(hash(path)))
        mspec = importlib.util.spec_from_file_location(mod_name, path)
        if mspec is None or mspec.loader is None:
            raise ValueError(f"ensemble: cannot import {target!r}")
        module = importlib.util.module_from_spec(mspec)
        sys.modules[mod_name] = module
        mspec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as e:
            raise ValueError(
                f"ensemble: cannot import module {target!r} of spec {spec!r}: {e}"
            ) from e
    if not hasattr(module, name):
        raise ValueError(f"ensemble: {target!r} has no attribute {name!r}")
    obj = getattr(module, name)
    members = obj() if callable(obj) and not isinstance(obj, nn.Module) else obj
    return _check_members(members, spec)


def _check_members(members: Any, what: str) -> list[nn.Module]:
    """``members`` as a non-empty list of ``nn.Module``; ``what`` names its source in errors."""
    if isinstance(members, nn.Module) and not isinstance(members, nn.ModuleList):
        raise TypeError(f"ensemble: {what} gave a single nn.Module; expected a list of members")
    try:
        out = list(members)
    except TypeError as e:
        raise TypeError(
            f"ensemble: {what} gave {type(members).__name__}, expected a list of nn.Module"
        ) from e
    if not out:
        raise ValueError(f"ensemble: {what} gave no members")
    for i, m in enumerate(out):
        if not isinstance(m, nn.Module):
            raise TypeError(
                f"ensemble: member {i} of {what} is {type(m).__name__}, expected nn.Module"
            )
    return out


def resolve_ensemble(ensemble: EnsembleLike) -> tuple[list[nn.Module], str]:
    """The members of an ensemble argument and its description for the cache metadata.

    Internal API of :mod:`midas_loss.offline`.

    Args:
        ensemble: A spec string, a sequence of members, or a callable returning them.

    Returns:
        ``(members, description)``: the spec itself, ``module:qualname`` of a callable, or the
        members' class names.
    """
    if isinstance(ensemble, str):
        return load_ensemble(ensemble), ensemble
    if callable(ensemble) and not isinstance(ensemble, (nn.Module, Sequence)):
        members = _check_members(ensemble(), getattr(ensemble, "__qualname__", "ensemble()"))
        return members, getattr(ensemble, "__module__", "") + ":" + getattr(
            ensemble, "__qualname__", "?"
        )
    members = _check_members(ensemble, "the ensemble")
    return members, "[" + ", ".join(type(m).__name__ for m in members) + "]"


def load_models(spec: str) -> list[tuple[str, nn.Module]]:
    """Resolve ``[NAME=]SPEC`` to named models, with generate's spec convention.

    ``SPEC`` is ``path/to/file.py:fn`` or ``package.module:fn`` where ``fn`` returns a list of
    ``nn.Module`` (or is one), as for ``midas-loss generate --ensemble``
    (:func:`load_ensemble`); every entry is evaluated as a separate model (e.g. one per
    checkpoint). Names: ``NAME`` (or ``SPEC``) for a single model, with ``[i]`` appended when
    there are several.

    Args:
        spec: ``[NAME=]SPEC``.

    Returns:
        ``[(name, model), ...]``.
    """
    name = None
    text = spec
    if "=" in spec:
        name, text = spec.split("=", 1)
        if not name:
            raise ValueError(f"model: expected NAME=SPEC with a non-empty NAME, got {spec!r}")
    members = load_ensemble(text)
    base = name or text
    if len(members) == 1:
        return [(base, members[0])]
    return [(f"{base}[{i}]", m) for i, m in enumerate(members)]
