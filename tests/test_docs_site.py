"""The API reference site (mkdocs.yml): a strict build (every warning an error) that puts every
name of ``midas_loss.__all__`` and of each public subpackage's ``__all__`` on it.

Skipped, with the reason, where the ``docs`` extra is not installed.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The subpackages whose ``__all__`` is user API (the others, ``core``, ``kernels`` and
#: ``offline``, say in their docstrings that they are internal).
PUBLIC = (
    "midas_loss",
    "midas_loss.adapters",
    "midas_loss.cli",
    "midas_loss.datasets",
    "midas_loss.io",
    "midas_loss.official",
    "midas_loss.openstereo",
    "midas_loss.toy",
)

_MISSING = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
            if importlib.util.find_spec(m.split(".")[0]) is None
            or (m.count(".") and importlib.util.find_spec(m) is None)]

pytestmark = pytest.mark.skipif(
    bool(_MISSING), reason=f"the docs extra is not installed (no {', '.join(_MISSING)}): pip install -e '.[docs]'"
)


def _inventory(site: Path) -> set[str]:
    """The object names of mkdocstrings' Sphinx inventory (``objects.inv``: four header lines,
    then zlib-compressed lines ``name domain:role priority uri display``)."""
    raw = (site / "objects.inv").read_bytes()
    body = zlib.decompress(raw.split(b"\n", 4)[4]).decode()
    return {line.split(" ", 1)[0] for line in body.splitlines() if line}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    return out


def test_strict_build_passes(site: Path) -> None:
    assert (site / "index.html").is_file()
    assert (site / "api" / "midas_loss" / "index.html").is_file()


@pytest.mark.parametrize("package", PUBLIC)
def test_every_public_name_is_on_the_site(site: Path, package: str) -> None:
    names = _inventory(site)
    module = importlib.import_module(package)
    page = site / "api" / package.removeprefix("midas_loss.") / "index.html"  # api/midas_loss, api/io, ...
    missing = []
    for name in module.__all__:
        obj = getattr(module, name)
        where = {f"{package}.{name}"}
        if hasattr(obj, "__module__") and hasattr(obj, "__qualname__"):
            where.add(f"{obj.__module__}.{obj.__qualname__}")  # a function named as its module
        if where & names:
            continue
        if name.startswith("__") and page.is_file() and name in page.read_text(encoding="utf-8"):
            continue  # dunders (__version__) are named in the page's text
        missing.append(name)
    assert not missing, f"{package}: not on the API site: {missing}"
