"""Apply and revert the adapter patches on an upstream checkout (``python -m midas_loss.adapters``).

The patches are files under the repository's top-level ``adapters/<repo>/*.patch`` (or the
folder named by ``$MIDAS_ADAPTERS_DIR``). ``apply`` checks that PATH is a git checkout at the
pinned commit (``--force`` accepts another one), that the patch is not applied yet, runs
``git apply --check`` and then ``git apply``; ``revert`` runs ``git apply --reverse`` after the
same checks. Nothing is committed. The pinned commits and flags are those of
:data:`~midas_loss.adapters.repositories.REPOSITORIES` (internal API).
"""

from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from .repositories import REPOSITORIES

__all__ = ["apply_patches", "main", "patch_dir", "patch_files", "revert_patches", "status"]


def patch_dir() -> Path:
    """The folder holding ``<repo>/*.patch``: ``$MIDAS_ADAPTERS_DIR`` or ``<checkout>/adapters``."""
    env = os.environ.get("MIDAS_ADAPTERS_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "adapters"


def patch_files(name: str) -> list[Path]:
    """The patch files of repository ``name`` in application order."""
    if name not in REPOSITORIES:
        raise ValueError(f"repo: expected one of {', '.join(map(repr, REPOSITORIES))}, got {name!r}")
    files = sorted(Path(p) for p in glob.glob(str(patch_dir() / name / "*.patch")))
    if not files:
        raise ValueError(f"repo: no patch files under {patch_dir() / name}")
    return files


def _git(path: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["git", "-C", path, *args], capture_output=True, text=True, check=False
    )


def _check_checkout(name: str, path: str, force: bool) -> str:
    if not os.path.isdir(path):
        raise ValueError(f"path: {path!r} is not a folder")
    top = _git(path, "rev-parse", "--show-toplevel")
    if top.returncode != 0:
        raise ValueError(f"path: {path!r} is not a git checkout ({top.stderr.strip()})")
    if os.path.realpath(top.stdout.strip()) != os.path.realpath(path):
        raise ValueError(
            f"path: expected the top folder of the {REPOSITORIES[name].github} checkout, got {path!r} "
            f"inside {top.stdout.strip()!r}"
        )
    head = _git(path, "rev-parse", "HEAD").stdout.strip()
    want = REPOSITORIES[name].commit
    if head != want and not force:
        raise ValueError(
            f"path: expected {REPOSITORIES[name].github} at the pinned commit {want}, found {head or 'no commit'} "
            "(check out the pinned commit, or pass --force to try anyway)"
        )
    return head


def _applied(path: str, files: Sequence[Path]) -> bool:
    r = _git(path, "apply", "--reverse", "--check", *map(str, files))
    return r.returncode == 0


def status(name: str, path: str) -> str:
    """``"applied"``, ``"not applied"`` or ``"conflicts"`` for the checkout at ``path``."""
    files = patch_files(name)
    path = os.path.abspath(path)
    _check_checkout(name, path, force=True)
    if _applied(path, files):
        return "applied"
    if _git(path, "apply", "--check", *map(str, files)).returncode == 0:
        return "not applied"
    return "conflicts"


def apply_patches(
    name: str, path: str, *, force: bool = False, echo: Callable[[str], None] = print
) -> None:
    """Apply the patches of ``name`` to the checkout at ``path`` (see the module docstring).

    Raises:
        ValueError: Not a checkout / wrong commit (without ``force``) / already applied /
            ``git apply --check`` fails (its message is included).
    """
    files = patch_files(name)
    path = os.path.abspath(path)
    head = _check_checkout(name, path, force)
    if _applied(path, files):
        raise ValueError(f"path: the {name} patches are already applied to {path}")
    check = _git(path, "apply", "--check", "--whitespace=nowarn", *map(str, files))
    if check.returncode != 0:
        raise ValueError(f"git apply --check failed on {path} (commit {head}):\n{check.stderr.strip()}")
    done = _git(path, "apply", "--whitespace=nowarn", *map(str, files))
    if done.returncode != 0:  # pragma: no cover - --check passed
        raise ValueError(f"git apply failed on {path}:\n{done.stderr.strip()}")
    echo(f"applied {len(files)} patch file(s) to {path} ({REPOSITORIES[name].github} @ {head[:12]})")
    echo("new flags of main.py:")
    for f in REPOSITORIES[name].flags:
        echo("  " + f)


def revert_patches(
    name: str, path: str, *, force: bool = False, echo: Callable[[str], None] = print
) -> None:
    """Undo :func:`apply_patches` (``git apply --reverse``)."""
    files = patch_files(name)
    path = os.path.abspath(path)
    _check_checkout(name, path, force)
    if not _applied(path, files):
        raise ValueError(
            f"path: the {name} patches are not applied to {path} (or the patched files were edited since)"
        )
    done = _git(path, "apply", "--reverse", "--whitespace=nowarn", *map(str, files))
    if done.returncode != 0:  # pragma: no cover - the reverse check passed
        raise ValueError(f"git apply --reverse failed on {path}:\n{done.stderr.strip()}")
    echo(f"reverted the {name} patches in {path}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m midas_loss.adapters``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m midas_loss.adapters",
        description="Patch an upstream stereo repository for MIDAS training.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for cmd, text in (
        ("apply", "apply the patches"),
        ("revert", "undo the patches"),
        ("status", "say whether the patches are applied"),
    ):
        p = sub.add_parser(cmd, help=text)
        p.add_argument("repo", choices=sorted(REPOSITORIES))
        p.add_argument("path", help="the upstream git checkout")
        if cmd != "status":
            p.add_argument("--force", action="store_true", help="accept a commit other than the pinned one")
    args = parser.parse_args(argv)
    try:
        if args.command == "apply":
            apply_patches(args.repo, args.path, force=args.force)
        elif args.command == "revert":
            revert_patches(args.repo, args.path, force=args.force)
        else:
            print(status(args.repo, args.path))
    except ValueError as e:
        print(f"midas_loss.adapters {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0
