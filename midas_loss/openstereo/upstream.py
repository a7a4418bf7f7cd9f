"""The OpenStereo checkout: the pinned commit, its import path and the stand-ins for its heavy
optional models (internal API).

``import stereo.modeling`` at the pinned commit imports every model's trainer, FoundationStereo
and Fast-FoundationStereo included, and raises unless their optional dependencies (flash-attn,
DINOv2, recent timm layers, ...) import. The models MIDAS supports need none of them, so
:func:`stub_optional_models` puts stand-in modules for those two trainers in ``sys.modules``
first; their ``Trainer`` raises a clear error if a config asks for them. The same ``__init__``
checks ``from timm.layers import DropPath`` (timm >= 0.9) for Fast-FoundationStereo, while
IGEV's feature extractor at that commit needs timm 0.4.12 (OpenStereo's requirements pin: it
reads ``act1`` of a ``features_only`` MobileNetV2); with such a timm, ``timm.layers`` is made
an alias of ``timm.models.layers``, which holds the same ``DropPath``.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
import types
from collections.abc import Sequence
from typing import Any

__all__ = [
    "OPTIONAL_TRAINERS",
    "PINNED_COMMIT",
    "CheckoutError",
    "add_to_path",
    "alias_timm_layers",
    "check_checkout",
    "checkout_commit",
    "stub_optional_models",
]

#: The OpenStereo commit (branch v2, 2026-05-25) the plug-in is written and tested against.
PINNED_COMMIT = "23d71c92e33ad1f80dfc42bf29f5c6a914d38769"

#: Trainer modules whose imports are heavy and optional; stubbed by :func:`stub_optional_models`.
OPTIONAL_TRAINERS: tuple[str, ...] = (
    "stereo.modeling.models.foundationstereo.trainer",
    "stereo.modeling.models.fast_foundationstereo.trainer",
)

#: Files that make a folder an OpenStereo checkout.
_MARKERS = ("stereo/modeling/__init__.py", "stereo/datasets/__init__.py", "tools/train.py")


class CheckoutError(RuntimeError):
    """The folder is not an OpenStereo checkout, or not at the pinned commit."""


def checkout_commit(root: str | os.PathLike[str]) -> str | None:
    """The commit checked out in ``root`` (``git rev-parse HEAD``), or None when git cannot tell
    (no git, not a repository)."""
    try:
        out = subprocess.run(
            ["git", "-C", os.fspath(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    sha = out.stdout.strip()
    return sha if out.returncode == 0 and len(sha) == 40 else None


def check_checkout(root: str | os.PathLike[str], *, force: bool = False) -> str | None:
    """Check that ``root`` is an OpenStereo checkout at :data:`PINNED_COMMIT`.

    Args:
        root: The checkout's top folder (where ``tools/train.py`` is).
        force: Accept another commit, or a folder whose commit git cannot tell.

    Returns:
        The commit, or None when it cannot be told (only with ``force``).

    Raises:
        CheckoutError: ``root`` lacks OpenStereo's files, or is at another (or an unknown)
            commit and ``force`` is not set; the message names both commits.
    """
    top = os.path.abspath(os.fspath(root))
    missing = [m for m in _MARKERS if not os.path.isfile(os.path.join(top, m))]
    if missing:
        raise CheckoutError(
            f"root: expected an OpenStereo checkout (with {', '.join(_MARKERS)}), "
            f"{top} lacks {', '.join(missing)}; run from the checkout's top folder"
        )
    commit = checkout_commit(top)
    if commit != PINNED_COMMIT and not force:
        got = commit if commit is not None else "a commit git cannot tell (no git repository)"
        raise CheckoutError(
            f"commit: expected OpenStereo at {PINNED_COMMIT}, {top} is at {got}; check out the "
            "pinned commit, or force another one (--midas_force_commit / force=True) at your risk"
        )
    return commit


def add_to_path(root: str | os.PathLike[str]) -> str:
    """Put ``root`` first on ``sys.path`` (once), as OpenStereo's scripts do; returns it."""
    top = os.path.abspath(os.fspath(root))
    if top not in sys.path:
        sys.path.insert(0, top)
    return top


def _stub_trainer(module_name: str) -> type:
    class Trainer:
        """Stand-in for an optional OpenStereo trainer that midas_loss did not import."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            raise RuntimeError(
                f"{module_name} was replaced by a stand-in (midas_loss.openstereo stubs the "
                "optional FoundationStereo models, whose dependencies MIDAS's models do not "
                "need); run without the stubs (--midas_no_stubs) to train it"
            )

    return Trainer


def stub_optional_models(names: Sequence[str] = OPTIONAL_TRAINERS) -> list[str]:
    """Put stand-in modules for the optional trainers in ``sys.modules``.

    Names already imported (real modules or earlier stubs) are left alone.

    Also calls :func:`alias_timm_layers`.

    Returns:
        The names stubbed by this call.
    """
    alias_timm_layers()
    done = []
    for name in names:
        if name in sys.modules:
            continue
        mod = types.ModuleType(name, "midas_loss.openstereo stand-in for an optional trainer")
        mod.Trainer = _stub_trainer(name)  # type: ignore[attr-defined]
        mod.__all__ = {}  # type: ignore[attr-defined]
        mod.MIDAS_STUB = True  # type: ignore[attr-defined]
        sys.modules[name] = mod
        done.append(name)
    return done


def alias_timm_layers() -> bool:
    """Make ``timm.layers`` an alias of ``timm.models.layers`` for a timm older than 0.9.

    Returns:
        Whether the alias was made (False: no timm, or a timm that has ``timm.layers``).
    """
    if "timm.layers" in sys.modules or importlib.util.find_spec("timm") is None:
        return False
    if importlib.util.find_spec("timm.layers") is not None:
        return False
    sys.modules["timm.layers"] = importlib.import_module("timm.models.layers")
    return True
