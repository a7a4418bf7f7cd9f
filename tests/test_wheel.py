"""The built wheel and sdist ship the adapter patches; an installed wheel applies them.

Builds the sdist from a copy of the source tree and the wheel from the sdist (``pip wheel
--no-deps --no-build-isolation``), checks that both hold the patch files byte for byte (the
wheel every package too), installs the wheel (not editable) into a fresh venv that sees the
packages of the interpreter running the tests (so torch is reused), and there applies, inspects
and reverts the shipped patches on fake upstream checkouts without ``MIDAS_ADAPTERS_DIR``, and
checks a target cache against a GwcNet training list with the installed ``check`` command.

The fresh venv is not ``--system-site-packages``: run from a venv, that would inherit the *base*
interpreter's site-packages, not the venv's, and miss a torch installed into the venv. It gets a
``.pth`` file naming the site directories of the interpreter that made it instead (see
:data:`MAKE_VENV`), whether that interpreter is a venv's or not.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest
from test_adapters_cache import SAMPLES, _write
from test_adapters_patching import upstream_fake

from midas_loss.adapters.repositories import REPOSITORIES
from midas_loss.io import write_filelist

ROOT = Path(__file__).resolve().parents[1]
IGNORE = shutil.ignore_patterns(".git", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis",
                                ".benchmarks", "out", "runs")

#: Run by an interpreter with the new venv's folder as its argument: makes the venv (no pip, no
#: system site-packages) and a ``.pth`` file in its site-packages naming every site directory on
#: that interpreter's ``sys.path`` (its own, its base's if it inherits them, those its ``.pth``
#: files add), after the venv's own; prints the venv's python and site-packages as JSON. Plain
#: path lines: the ``.pth`` files in those folders (an editable install of the checkout) are
#: not run, so the venv imports what is installed into it first and the rest from outside.
MAKE_VENV = r"""
import json, os, subprocess, sys, venv
from pathlib import Path

dest = Path(sys.argv[1])
sites = [p for p in sys.path if Path(p).name in ("site-packages", "dist-packages") and Path(p).is_dir()]
venv.create(dest, with_pip=False, symlinks=os.name != "nt")
python = dest / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                         capture_output=True, text=True, check=True).stdout.strip()
Path(purelib, "_midas_outer_environment.pth").write_text("".join(p + "\n" for p in dict.fromkeys(sites)))
print(json.dumps([str(python), purelib]))
"""

SCRIPT = r"""
import contextlib, io, json, runpy, sys
import midas_loss
from midas_loss.adapters import patching

REPOS, CHECK = (json.loads(a) for a in sys.argv[1:3])  # before run() rewrites sys.argv

def run(argv, module=False):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        if module:  # python -m midas_loss.adapters ...
            sys.argv = ["midas_loss.adapters", *argv]
            try:
                runpy.run_module("midas_loss.adapters", run_name="__main__")
                code = 0
            except SystemExit as e:
                code = e.code
        else:
            code = patching.main(argv)
    return [code, out.getvalue(), err.getvalue()]

result = {"file": midas_loss.__file__, "patch_dir": str(patching.patch_dir()), "runs": {}}
for name, repo in REPOS.items():
    result["runs"][name] = [
        run(["apply", name, repo], module=True),
        run(["apply", name, repo, "--force"], module=True),
        run(["status", name, repo]),
        run(["revert", name, repo, "--force"]),
        run(["status", name, repo]),
    ]
result["check"] = run(CHECK, module=True)
print(json.dumps(result))
"""


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}"
    return r


def _make_venv(python: Path, dest: Path, env: dict[str, str]) -> tuple[Path, Path]:
    """A venv at ``dest`` seeing what ``python`` sees (:data:`MAKE_VENV`): (its python, its
    site-packages)."""
    out = _run([str(python), "-c", MAKE_VENV, str(dest)], dest.parent, env).stdout
    made, site = json.loads(out.splitlines()[-1])
    return Path(made), Path(site)


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MIDAS_ADAPTERS_DIR")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def test_a_venv_made_inside_a_venv_sees_the_packages_of_the_outer_one(tmp_path: Path) -> None:
    """The user's setup: torch installed into a venv, the tests run by that venv's python."""
    env = _clean_env()
    outer, outer_site = _make_venv(Path(sys.executable), tmp_path / "outer", env)
    # a package that only the outer venv holds, as torch is when the base interpreter has none
    (outer_site / "midas_only_in_outer.py").write_text("WHERE = 'outer'\n")
    inner, inner_site = _make_venv(outer, tmp_path / "inner", env)
    probe = (
        "import json, sys, importlib.util, midas_only_in_outer as m; "
        "print(json.dumps([m.WHERE, sys.prefix, importlib.util.find_spec('torch') is not None]))"
    )
    where, prefix, torch_found = json.loads(_run([str(inner), "-c", probe], tmp_path, env).stdout)
    assert where == "outer"
    assert Path(prefix).resolve() == (tmp_path / "inner").resolve()  # pip installs into it
    assert torch_found  # through the outer venv, from the interpreter running these tests
    assert inner_site.resolve().is_relative_to((tmp_path / "inner").resolve())


def _packages(names: list[str]) -> set[str]:
    return {str(Path(n).parent).replace("/", ".") for n in names if n.endswith("/__init__.py")}


def test_wheel_ships_the_patches_and_applies_them(tmp_path: Path) -> None:
    # setuptools first: on Python < 3.12 its distutils shim turns itself off in this process
    # once "pip" has been looked up, and a later import of setuptools (inductor's C++ builder)
    # then fails.
    for mod in ("setuptools", "venv", "pip"):
        if mod == "pip" and importlib.util.find_spec("setuptools") is not None:
            importlib.import_module("setuptools")
        if importlib.util.find_spec(mod) is None:
            pytest.skip(f"{mod} is not available, so the wheel cannot be built and installed here")
    src, dist = tmp_path / "src", tmp_path / "dist"
    shutil.copytree(ROOT, src, ignore=IGNORE)
    env = _clean_env()
    # the sdist, then the wheel built from it (as `python -m build` and `pip install <sdist>` do):
    # the wheel of a checkout holds the same files whenever the sdist holds every file it needs
    _run([sys.executable, "-c", f"from setuptools import build_meta; build_meta.build_sdist({str(dist)!r})"], src, env)
    (sdist,) = dist.glob("*.tar.gz")
    shipped = {p.relative_to(ROOT / "adapters").as_posix(): p.read_bytes() for p in (ROOT / "adapters").glob("*/*.patch")}
    assert set(shipped) == {f"{name}/0001-midas-loss.patch" for name in REPOSITORIES}
    source = _packages([p.relative_to(ROOT).as_posix() for p in (ROOT / "midas_loss").rglob("__init__.py")])
    with tarfile.open(sdist) as tf:
        top = tf.getnames()[0].split("/")[0]
        got = {rel: tf.extractfile(f"{top}/adapters/{rel}").read() for rel in shipped}  # type: ignore[union-attr]
        tf.extractall(tmp_path / "sdist", **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    assert got == shipped
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
          "-w", str(dist), "."], tmp_path / "sdist" / top, env)
    (wheel,) = dist.glob("*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        assert {rel: zf.read(f"midas_loss/adapters/patches/{rel}") for rel in shipped} == shipped
        assert not [n for n in names if n.startswith("adapters/")]  # only under the package
    assert _packages(names) == source  # the explicit package list of pyproject.toml names them all

    venv = tmp_path / "venv"
    python, _ = _make_venv(Path(sys.executable), venv, env)  # it sees this pip and torch
    _run([str(python), "-m", "pip", "install", "--no-deps", "--no-index", "--ignore-installed", "-q", str(wheel)],
         tmp_path, env)

    repos = {
        name: str(upstream_fake(tmp_path / "up" / name, ROOT / "adapters" / name / "0001-midas-loss.patch"))
        for name in REPOSITORIES
    }
    before = {name: {p: p.read_bytes() for p in Path(repo).rglob("*.py")} for name, repo in repos.items()}
    # a GwcNet-style training list and its cache, for `python -m midas_loss.adapters check`
    cache, gwcnet = tmp_path / "cache", tmp_path / "GwcNet"
    for _, gwc, _ in SAMPLES:
        _write(cache, gwc, 1.0)
    (gwcnet / "filenames").mkdir(parents=True)
    rows = [(g.replace("disparity", "frames_finalpass").replace(".pfm", ".png"),) * 2 + (g,) for _, g, _ in SAMPLES]
    write_filelist(gwcnet / "filenames" / "sceneflow_train.txt", rows)
    check = ["check", "gwcnet", str(gwcnet), "--midas-cache", str(cache)]
    out = _run([str(python), "-c", SCRIPT, json.dumps(repos), json.dumps(check)], tmp_path, env).stdout
    result = json.loads(out.splitlines()[-1])
    site = venv.resolve()
    assert Path(result["file"]).resolve().is_relative_to(site), result["file"]  # the wheel, not the checkout
    assert Path(result["patch_dir"]).resolve() == Path(result["file"]).resolve().parent / "adapters" / "patches"
    for name, repo in repos.items():
        refused, applied, status, reverted, status_after = result["runs"][name]
        assert refused[0] == 2 and "pinned commit" in refused[2]  # a fake checkout is at another commit
        assert applied[0] == 0 and f"applied 1 patch file(s) to {repo}" in applied[1], applied
        assert status == [0, "applied\n", ""]
        assert reverted[0] == 0 and "reverted the" in reverted[1], reverted
        assert status_after == [0, "not applied\n", ""]
        assert {p: p.read_bytes() for p in Path(repo).rglob("*.py")} == before[name]
    code, stdout, _ = result["check"]
    assert code == 0 and "3 training samples, all cached" in stdout, result["check"]
