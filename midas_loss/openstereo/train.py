"""Launcher: OpenStereo's own training entry point with MIDAS registered.

Run from the top folder of an OpenStereo checkout (pinned commit
``23d71c92e33ad1f80dfc42bf29f5c6a914d38769``), with OpenStereo's arguments::

    torchrun --nproc_per_node N -m midas_loss.openstereo.train --dist_mode --cfg_file CFG
    python -m midas_loss.openstereo.train --cfg_file CFG          # one process

Steps: check the commit, stub the optional heavy models, import ``stereo``, read the config's
``MIDAS:`` section, register the MIDAS trainer, data set and collate function
(:func:`midas_loss.openstereo.trainers.register`), then run ``tools/train.py``'s ``main()``
with the remaining arguments. Options of this launcher (removed before OpenStereo parses):

* ``--midas_force_commit``: accept a checkout at another commit (or without git).
* ``--midas_cpu``: run on CPUs (gloo instead of NCCL, no CUDA device; for tests).
* ``--midas_data_path NAME=PATH``: set ``cfgs/data_basic.py``'s ``DATA_PATH_DICT[NAME]`` for
  this run (repeatable), instead of editing that file.
* ``--midas_no_stubs``: import the optional FoundationStereo models for real.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import Any

from .config import midas_config
from .online import online_note
from .targets import target_note
from .trainers import cpu_process, register
from .upstream import PINNED_COMMIT, add_to_path, check_checkout, stub_optional_models

__all__ = ["build_parser", "load_entry_point", "main", "prepare"]


_EPILOG = f"""\
Every other argument goes to OpenStereo's tools/train.py: its config file (--cfg_file CFG,
required; a MIDAS: section turns MIDAS on, see docs/openstereo.md), --dist_mode under torchrun,
and the rest of its options, which `python tools/train.py --help` lists in an OpenStereo
checkout. Run from the top folder of that checkout, at commit {PINNED_COMMIT[:7]}:

  torchrun --nproc_per_node N -m midas_loss.openstereo.train --dist_mode --cfg_file CFG
  python -m midas_loss.openstereo.train --cfg_file CFG          # one process
"""


def build_parser() -> argparse.ArgumentParser:
    """The launcher's own options (OpenStereo's pass through); ``-h``/``--help`` prints them
    and where OpenStereo's are, without an OpenStereo checkout."""
    p = argparse.ArgumentParser(
        prog="python -m midas_loss.openstereo.train",
        description="OpenStereo's tools/train.py with MIDAS (a MIDAS: section in --cfg_file).\n"
        "The --midas_* options are this launcher's; they are removed before OpenStereo parses.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--midas_force_commit", action="store_true",
                   help="accept a checkout at another commit (or without git)")
    p.add_argument("--midas_cpu", action="store_true",
                   help="run on CPUs: gloo instead of NCCL, no CUDA device (for tests)")
    p.add_argument("--midas_no_stubs", action="store_true",
                   help="import the optional FoundationStereo models for real")
    p.add_argument("--midas_data_path", action="append", default=[], metavar="NAME=PATH",
                   help="set cfgs/data_basic.py's DATA_PATH_DICT[NAME] for this run (repeatable)")
    return p


def _cfg_file(rest: Sequence[str]) -> str:
    for i, a in enumerate(rest):
        if a == "--cfg_file" and i + 1 < len(rest):
            return rest[i + 1]
        if a.startswith("--cfg_file="):
            return a.split("=", 1)[1]
    raise ValueError("--cfg_file: expected OpenStereo's config file argument, got none")


def _data_paths(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--midas_data_path: expected NAME=PATH, got {item!r}")
        out[name] = path
    return out


def load_entry_point(root: str) -> ModuleType:
    """OpenStereo's ``tools/train.py`` as a module (``main()`` not run)."""
    path = os.path.join(root, "tools", "train.py")
    spec = importlib.util.spec_from_file_location("openstereo_tools_train", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def prepare(root: str, cfg_file: str, *, force: bool = False, cpu: bool = False, stubs: bool = True,
            data_paths: dict[str, str] | None = None) -> list[str]:
    """Everything but running: check, stub, import, read ``MIDAS:``, register; print (rank 0)
    the baseline ``MIDAS.TARGET`` and how it is trained, and with ``MIDAS.ONLINE_ENSEMBLE``
    what the online targets allow and see.

    Returns:
        What was registered (see :func:`~midas_loss.openstereo.trainers.register`).
    """
    check_checkout(root, force=force)
    add_to_path(root)
    if stubs:
        stub_optional_models()
    importlib.import_module("stereo.modeling")
    importlib.import_module("stereo.datasets")
    common = importlib.import_module("stereo.utils.common_utils")
    cfgs: Any = common.config_loader(cfg_file)
    if data_paths:
        importlib.import_module("cfgs.data_basic").DATA_PATH_DICT.update(data_paths)
    midas = midas_config(cfgs.get("MIDAS"))
    done = register(cfgs, midas, cpu=cpu)
    note = None if midas is None else target_note(midas, int(cfgs["MODEL"]["MAX_DISP"]))
    if note is not None and int(os.environ.get("RANK", "0")) == 0:
        print("midas_loss.openstereo: " + note, flush=True)
    if midas is not None and midas.online and int(os.environ.get("RANK", "0")) == 0:
        names = [str(t.get("NAME")) for t in cfgs["DATA_CONFIG"]["DATA_TRANSFORM"].get("TRAINING") or []]
        print("midas_loss.openstereo: " + online_note(names, str(midas.online_ensemble), midas.online_margin if midas.online_windows else None), flush=True)
    return done


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the launcher's options, :func:`prepare`, then run OpenStereo's ``main()``.

    ``-h``/``--help`` prints the launcher's options and exits (status 0); a missing
    ``--cfg_file`` or a malformed ``--midas_data_path`` prints the usage and exits (status 2).
    """
    parser = build_parser()
    ours, rest = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    root = os.getcwd()
    try:
        cfg_file, data_paths = _cfg_file(rest), _data_paths(ours.midas_data_path)
    except ValueError as e:
        parser.error(str(e))  # usage and the message, exit status 2
    done = prepare(
        root,
        cfg_file,
        force=ours.midas_force_commit,
        cpu=ours.midas_cpu,
        stubs=not ours.midas_no_stubs,
        data_paths=data_paths,
    )
    if done and int(os.environ.get("RANK", "0")) == 0:
        print("midas_loss.openstereo: registered " + ", ".join(done), flush=True)
    entry = load_entry_point(root)
    context = cpu_process() if ours.midas_cpu else contextlib.nullcontext()
    saved = sys.argv
    sys.argv = [os.path.join(root, "tools", "train.py"), *rest]
    try:
        with context:
            entry.main()
    finally:
        sys.argv = saved


if __name__ == "__main__":
    main()
