"""Apply and revert the adapter patches on an upstream checkout (``python -m midas_loss.adapters``);
``check`` runs the start-up cache check of :mod:`~midas_loss.adapters.cachecheck` alone.

The patches are ``<repo>/*.patch`` files: the installed package ships them as its data folder
``midas_loss/adapters/patches`` (built from the repository's top-level ``adapters/`` folder, their
one copy, which a source checkout uses directly); ``$MIDAS_ADAPTERS_DIR`` overrides both.

Every command first checks that PATH is the top folder of a git checkout at the pinned commit
(``--force`` accepts another one) and classifies each file the patches touch: *applied* (its hunks
reverse cleanly), *upstream* (they apply cleanly) or *conflicting* (neither), and whether it holds
local changes beyond that state (an upstream file that differs from ``HEAD``, an applied file that
differs from ``HEAD`` plus the patch). ``apply`` refuses a checkout that is already (partly) patched,
conflicts, or has local changes in the files it patches (``--force`` applies on top of such local
changes); ``revert`` reverses the applied files and names the files it cannot restore, with the
command that restores them. Nothing is committed. The pinned commits and flags are those of
:data:`~midas_loss.adapters.repositories.REPOSITORIES` (internal API).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import importlib.resources
import os
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from .cachecheck import check_cache, training_disparities
from .repositories import REPOSITORIES

__all__ = [
    "PatchState",
    "apply_patches",
    "main",
    "patch_dir",
    "patch_files",
    "patch_state",
    "revert_patches",
    "status",
]


def patch_dir() -> Path:
    """The folder holding ``<repo>/*.patch``.

    ``$MIDAS_ADAPTERS_DIR`` when set, else the installed package's data folder
    ``midas_loss/adapters/patches`` (wheel and sdist installs), else the top-level ``adapters/``
    folder of the source checkout this module runs from (editable installs).

    Raises:
        ValueError: ``$MIDAS_ADAPTERS_DIR`` is not a folder, or no patch folder is found.
    """
    env = os.environ.get("MIDAS_ADAPTERS_DIR")
    if env:
        if not os.path.isdir(env):
            raise ValueError(f"MIDAS_ADAPTERS_DIR: expected a folder holding <repo>/*.patch, got {env!r}")
        return Path(env)
    packaged = importlib.resources.files(__package__) / "patches"
    if isinstance(packaged, Path) and packaged.is_dir():
        return packaged
    checkout = Path(__file__).resolve().parents[2]
    if (checkout / "adapters").is_dir() and (checkout / "pyproject.toml").is_file():
        return checkout / "adapters"
    raise ValueError(
        f"patches: expected the data folder {packaged} of the installed package or the adapters/ folder "
        f"of a source checkout at {checkout}, found neither (reinstall midas-loss or set MIDAS_ADAPTERS_DIR)"
    )


def patch_files(name: str) -> list[Path]:
    """The patch files of repository ``name`` in application order."""
    if name not in REPOSITORIES:
        raise ValueError(f"repo: expected one of {', '.join(map(repr, REPOSITORIES))}, got {name!r}")
    folder = patch_dir() / name
    files = sorted(Path(p) for p in glob.glob(str(folder / "*.patch")))
    if not files:
        raise ValueError(f"repo: no patch files under {folder}")
    return files


@dataclasses.dataclass(frozen=True)
class PatchState:
    """What the patches of one repository find in a checkout.

    Attributes:
        applied: Files whose hunks are applied.
        upstream: Files whose hunks are not applied (and would apply).
        conflicts: Files in neither state (edited, partly patched, missing).
        local_changes: Applied or upstream files with further local changes.
    """

    applied: tuple[str, ...]
    upstream: tuple[str, ...]
    conflicts: tuple[str, ...]
    local_changes: tuple[str, ...]

    @property
    def state(self) -> str:
        """``"applied"``, ``"not applied"``, ``"partially applied"`` or ``"conflicts"``."""
        if self.conflicts:
            return "conflicts"
        if self.applied and self.upstream:
            return "partially applied"
        return "applied" if self.applied else "not applied"

    def lines(self) -> list[str]:
        """The state and, one line each, the files behind it (what ``status`` prints)."""
        out = [self.state]
        if self.state in ("partially applied", "conflicts"):
            out += [f"applied to: {_names(self.applied)}"] if self.applied else []
            out += [f"not applied to: {_names(self.upstream)}"] if self.upstream else []
        if self.conflicts:
            out.append(f"conflicting local changes (neither upstream nor patched): {_names(self.conflicts)}")
        if self.local_changes:
            out.append(f"local changes beyond the {'patch' if self.applied else 'pinned commit'}: "
                       f"{_names(self.local_changes)}")
        return out


def _names(files: Sequence[str]) -> str:
    return ", ".join(files)


def _git(path: str, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["git", "-C", path, *args], capture_output=True, text=True, check=False,
        env=None if env is None else {**os.environ, **env},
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


def _touched(path: str, patches: Sequence[Path]) -> list[str]:
    """The files the patches touch, in the order they first appear."""
    r = _git(path, "apply", "--numstat", "-z", *map(str, patches))
    if r.returncode != 0:
        raise ValueError(f"patches: git apply --numstat cannot read {_names(list(map(str, patches)))}:\n{r.stderr.strip()}")
    fields = r.stdout.split("\0")
    files: list[str] = []
    i = 0
    while i < len(fields) and fields[i]:
        name = fields[i].split("\t", 2)[2]
        if not name:  # a rename: "added\tdeleted\t" then the old and the new name
            name, i = fields[i + 2], i + 2
        if name not in files:
            files.append(name)
        i += 1
    return files


def _check(path: str, patches: Sequence[Path], files: Sequence[str], *flags: str) -> subprocess.CompletedProcess[str]:
    include = [f"--include={f}" for f in files]
    return _git(path, "apply", "--check", "--whitespace=nowarn", *flags, *include, *map(str, patches))


def _differ(path: str, files: Sequence[str], patches: Sequence[Path] | None) -> list[str]:
    """The ``files`` whose working copy differs from ``HEAD`` (plus ``patches`` when given)."""
    if not files:
        return []
    if patches is None:
        r = _git(path, "--literal-pathspecs", "diff", "--name-only", "-z", "--no-renames", "HEAD", "--", *files)
        return sorted(set(r.stdout.split("\0")) & set(files)) if r.returncode == 0 else list(files)
    with tempfile.TemporaryDirectory() as tmp:
        env = {"GIT_INDEX_FILE": os.path.join(tmp, "index")}
        if _git(path, "read-tree", "HEAD", env=env).returncode != 0:
            return list(files)
        out = []
        for f in files:  # HEAD plus the patch, one file at a time (a file it cannot patch differs)
            if _git(path, "apply", "--cached", "--whitespace=nowarn", f"--include={f}",
                    *map(str, patches), env=env).returncode != 0:
                out.append(f)
        rest = [f for f in files if f not in out]
        r = _git(path, "--literal-pathspecs", "diff", "--name-only", "-z", "--no-renames", "--", *rest, env=env) if rest else None
        if r is not None:
            out += sorted(set(r.stdout.split("\0")) & set(rest)) if r.returncode == 0 else rest
        return sorted(out)


def _inspect(path: str, patches: Sequence[Path]) -> PatchState:
    applied, upstream, conflicts = [], [], []
    for f in _touched(path, patches):
        if _check(path, patches, [f], "--reverse").returncode == 0:
            applied.append(f)
        elif _check(path, patches, [f]).returncode == 0:
            upstream.append(f)
        else:
            conflicts.append(f)
    local = sorted(_differ(path, applied, patches) + _differ(path, upstream, None))
    return PatchState(tuple(applied), tuple(upstream), tuple(conflicts), tuple(local))


def patch_state(name: str, path: str) -> PatchState:
    """The :class:`PatchState` of the checkout at ``path`` (any commit)."""
    patches = patch_files(name)
    path = os.path.abspath(path)
    _check_checkout(name, path, force=True)
    return _inspect(path, patches)


def status(name: str, path: str) -> str:
    """``"applied"``, ``"not applied"``, ``"partially applied"`` or ``"conflicts"`` (see
    :func:`patch_state` for the files behind it)."""
    return patch_state(name, path).state


def _restore_hint(path: str, files: Sequence[str]) -> str:
    return f"git -C {shlex.quote(path)} checkout HEAD -- {' '.join(map(shlex.quote, files))}"


def apply_patches(
    name: str, path: str, *, force: bool = False, echo: Callable[[str], None] = print
) -> None:
    """Apply the patches of ``name`` to the checkout at ``path`` (see the module docstring).

    Args:
        name: The repository (a key of ``REPOSITORIES``).
        path: Its checkout's top folder.
        force: Accept a commit other than the pinned one and local changes in the patched files.
        echo: Where the report goes.

    Raises:
        ValueError: Not a checkout / wrong commit / local changes in the patched files (both
            without ``force``) / already (partly) applied / conflicts (the files and
            ``git apply --check``'s message are included).
    """
    patches = patch_files(name)
    path = os.path.abspath(path)
    head = _check_checkout(name, path, force)
    st = _inspect(path, patches)
    if st.state == "applied":
        raise ValueError(f"path: the {name} patches are already applied to {path}")
    if st.state == "partially applied":
        raise ValueError(
            f"path: the {name} patches are partially applied to {path} (applied to {_names(st.applied)}; "
            f"not applied to {_names(st.upstream)}); run `python -m midas_loss.adapters revert {name} {path}` first"
        )
    if st.conflicts:
        check = _check(path, patches, st.conflicts)
        raise ValueError(
            f"git apply --check failed on {path} (commit {head}): local changes in {_names(st.conflicts)} "
            f"conflict with the patch:\n{check.stderr.strip()}"
        )
    if st.local_changes and not force:
        raise ValueError(
            f"path: {path} has local changes in files the {name} patches edit: {_names(st.local_changes)} "
            f"(commit or undo them, e.g. {_restore_hint(path, st.local_changes)}, or pass --force to patch on top of them)"
        )
    done = _git(path, "apply", "--whitespace=nowarn", *map(str, patches))
    if done.returncode != 0:
        raise ValueError(
            f"git apply failed on {path}:\n{done.stderr.strip()}\n"
            f"`python -m midas_loss.adapters status {name} {path}` lists what was written; "
            f"`python -m midas_loss.adapters revert {name} {path}` undoes it"
        )
    echo(f"applied {len(patches)} patch file(s) to {path} ({REPOSITORIES[name].github} @ {head[:12]})")
    if st.local_changes:
        echo(f"kept the local changes in {_names(st.local_changes)}")
    echo("new flags of main.py:")
    for f in REPOSITORIES[name].flags:
        echo("  " + f)


def revert_patches(
    name: str, path: str, *, force: bool = False, echo: Callable[[str], None] = print
) -> None:
    """Undo :func:`apply_patches`, also after a partial one.

    Reverses the hunks of every applied file (``git apply --reverse``); local changes beyond the
    patch are kept (and named).

    Args:
        name: The repository (a key of ``REPOSITORIES``).
        path: Its checkout's top folder.
        force: Accept a commit other than the pinned one.
        echo: Where the report goes.

    Raises:
        ValueError: Not a checkout / wrong commit (without ``force``) / not applied / files that
            are neither patched nor upstream (after reverting the others; the message names them
            and the command that restores them, which discards their local changes).
    """
    patches = patch_files(name)
    path = os.path.abspath(path)
    _check_checkout(name, path, force)
    st = _inspect(path, patches)
    if st.applied:
        include = [f"--include={f}" for f in st.applied]
        done = _git(path, "apply", "--reverse", "--whitespace=nowarn", *include, *map(str, patches))
        if done.returncode != 0:  # pragma: no cover - the reverse check of each file passed
            raise ValueError(f"git apply --reverse failed on {path}:\n{done.stderr.strip()}")
        echo(f"reverted the {name} patches in {_names(st.applied)} of {path}")
        kept = [f for f in st.local_changes if f in st.applied]
        if kept:
            echo(f"kept the local changes in {_names(kept)}")
    if st.conflicts:
        raise ValueError(
            f"path: {_names(st.conflicts)} in {path} are neither the upstream files nor patched "
            f"(a partial or conflicting apply, or local edits); restore them by hand, discarding their "
            f"local changes: {_restore_hint(path, st.conflicts)}"
        )
    if not st.applied:
        raise ValueError(f"path: the {name} patches are not applied to {path}")


def _check_command(args: argparse.Namespace) -> int:
    """``check``: the start-up cache check of a training run, without training."""
    disparities, root = training_disparities(
        REPOSITORIES[args.repo].samples, os.path.abspath(args.path), datapath=args.datapath,
        trainlist=args.trainlist,
    )
    report = check_cache(
        args.midas_cache, disparities, root=root, maxdisp=args.maxdisp, preset=args.preset, target="midas"
    )
    print("\n".join(report.lines()))
    return 2 if report.problems() else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m midas_loss.adapters``; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m midas_loss.adapters",
        description="Patch an upstream stereo repository for MIDAS training, or check a target cache.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for cmd, text, force in (
        ("apply", "apply the patches", "accept a commit other than the pinned one, and local changes in the patched files"),
        ("revert", "undo the patches (also a partial apply)", "accept a commit other than the pinned one"),
        ("status", "say whether the patches are applied, and list local changes", ""),
        ("check", "check that a target cache fits a training run (metadata only, what main.py checks at start-up)", ""),
    ):
        p = sub.add_parser(cmd, help=text)
        p.add_argument("repo", choices=sorted(REPOSITORIES))
        p.add_argument("path", help="the upstream git checkout")
        if force:
            p.add_argument("--force", action="store_true", help=force)
    c = sub.choices["check"]
    c.add_argument("--midas-cache", required=True, metavar="DIR", help="the cache of midas-loss generate --out DIR")
    c.add_argument("--datapath", default=None, help="the run's --datapath (PSMNet: required, its loader walks it)")
    c.add_argument("--trainlist", default=None, help="GwcNet/PCWNet: the run's --trainlist (default PATH/filenames/sceneflow_train.txt)")
    c.add_argument("--maxdisp", type=int, default=192, help="the run's --maxdisp (default 192)")
    c.add_argument("--preset", choices=("paper", "official"), default="paper", help="the run's --preset (default paper)")
    args = parser.parse_args(argv)
    try:
        if args.command == "apply":
            apply_patches(args.repo, args.path, force=args.force)
        elif args.command == "revert":
            revert_patches(args.repo, args.path, force=args.force)
        elif args.command == "check":
            return _check_command(args)
        else:
            print("\n".join(patch_state(args.repo, args.path).lines()))
    except ValueError as e:
        print(f"midas_loss.adapters {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0
