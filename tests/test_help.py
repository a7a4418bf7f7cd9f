"""Every entry point prints its usage and exits 0 on ``--help``, with or without OpenStereo.

The entry points: the ``midas-loss`` console script (as ``pyproject.toml`` declares it) and
each of its subcommands, ``python -m midas_loss``, ``python -m midas_loss.adapters`` and each
of its verbs, the OpenStereo launcher ``python -m midas_loss.openstereo.train`` (from a plain
folder and from an OpenStereo checkout, the fake one of these tests) and
``examples/mini_pipeline.py``. Each is run in this process as its ``__main__`` runs it; the
three ``python -m`` forms also in their own processes.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import runpy
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from midas_loss.adapters.repositories import REPOSITORIES

ROOT = Path(__file__).resolve().parents[1]
FAKE_OPENSTEREO = Path(__file__).resolve().parent / "fake_openstereo"
SUBCOMMANDS = ("generate", "evaluate", "demo")
VERBS = ("apply", "revert", "status", "check")


def _console_script(name: str) -> Callable[[], object]:
    """The function ``pyproject.toml``'s ``[project.scripts]`` names for ``name``."""
    text = (ROOT / "pyproject.toml").read_text()
    section = text.split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    match = re.search(rf'^{re.escape(name)}\s*=\s*"([\w.]+):(\w+)"', section, re.MULTILINE)
    assert match, f"[project.scripts] of pyproject.toml declares no {name!r}"
    return getattr(importlib.import_module(match[1]), match[2])


def _call(fn: Callable[[], object], prog: str, argv: list[str]) -> tuple[object, str, str]:
    """``fn()`` with ``sys.argv = [prog, *argv]``, as a script runs it: (exit status, stdout,
    stderr)."""
    out, err = io.StringIO(), io.StringIO()
    saved = sys.argv
    sys.argv = [prog, *argv]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = fn()
            except SystemExit as e:
                code = e.code
    finally:
        sys.argv = saved
    return code, out.getvalue(), err.getvalue()


def _module(name: str) -> Callable[[], object]:
    return lambda: runpy.run_module(name, run_name="__main__")


def _assert_help(result: tuple[object, str, str], usage: str, *words: str) -> None:
    code, out, err = result
    assert code in (0, None), f"exit status {code}\n{out}\n{err}"
    assert out.startswith(f"usage: {usage}"), out
    assert err == "", err
    for word in words:
        assert word in out, f"{word!r} is not in:\n{out}"


@pytest.mark.parametrize("sub", ["", *SUBCOMMANDS])
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_midas_loss_and_its_subcommands(sub: str, flag: str) -> None:
    argv = [sub, flag] if sub else [flag]
    usage = f"midas-loss {sub}".strip()
    words = SUBCOMMANDS if not sub else ()
    _assert_help(_call(_console_script("midas-loss"), "midas-loss", argv), usage, *words)
    # python -m midas_loss: the same parser under the same name
    _assert_help(_call(_module("midas_loss"), "python -m midas_loss", argv), usage, *words)


@pytest.mark.parametrize("verb", ["", *VERBS])
def test_the_adapters_command_and_its_verbs(verb: str) -> None:
    argv = [verb, "--help"] if verb else ["--help"]
    usage = f"python -m midas_loss.adapters {verb}".strip()
    words = VERBS if not verb else tuple(sorted(REPOSITORIES))
    _assert_help(_call(_module("midas_loss.adapters"), "midas_loss.adapters", argv), usage, *words)


@pytest.mark.parametrize("checkout", [False, True], ids=["plain folder", "OpenStereo checkout"])
def test_the_openstereo_launcher(checkout: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from midas_loss.openstereo import train

    monkeypatch.chdir(FAKE_OPENSTEREO if checkout else tmp_path)
    before = {m for m in sys.modules if m == "stereo" or m.startswith("stereo.")}
    launcher = "python -m midas_loss.openstereo.train"
    words = ("--midas_force_commit", "--midas_cpu", "--midas_no_stubs", "--midas_data_path",
             "--cfg_file", "python tools/train.py --help")
    # help comes first: OpenStereo's arguments (a config that does not exist) are not looked at
    for argv in (["--help"], ["-h"], ["--cfg_file", "missing.yaml", "--dist_mode", "--help"]):
        _assert_help(_call(train.main, launcher, argv), launcher, *words)
    assert {m for m in sys.modules if m == "stereo" or m.startswith("stereo.")} == before  # nothing imported


def test_the_openstereo_launcher_without_a_config_prints_its_usage(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from midas_loss.openstereo import train

    monkeypatch.chdir(tmp_path)
    code, out, err = _call(train.main, "train", [])
    assert code == 2 and out == ""
    assert err.startswith("usage: python -m midas_loss.openstereo.train")
    assert "error: --cfg_file: expected OpenStereo's config file argument, got none" in err


def test_the_example_script() -> None:
    script = str(ROOT / "examples" / "mini_pipeline.py")
    result = _call(lambda: runpy.run_path(script, run_name="__main__"), script, ["--help"])
    _assert_help(result, "mini_pipeline", "--quick", "--study")


@pytest.mark.parametrize("cwd", ["plain", "openstereo"])
def test_python_m_in_its_own_process(cwd: str, tmp_path: Path) -> None:
    """The three ``python -m`` entry points, started together, from a plain folder or an
    OpenStereo checkout."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(ROOT)  # this checkout, whatever is installed
    where = FAKE_OPENSTEREO if cwd == "openstereo" else tmp_path
    modules = {
        "midas_loss": "midas-loss",  # prog: the console script's name
        "midas_loss.adapters": "python -m midas_loss.adapters",
        "midas_loss.openstereo.train": "python -m midas_loss.openstereo.train",
    }
    procs = {
        mod: subprocess.Popen([sys.executable, "-m", mod, "--help"], cwd=where, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for mod in modules
    }
    for mod, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, f"python -m {mod} --help: exit status {proc.returncode}\n{out}\n{err}"
        assert out.startswith(f"usage: {modules[mod]}"), out
        assert err == "", err
