"""Opt-in: the start-up refusals and ``python -m midas_loss.adapters check`` on real checkouts.

Skipped unless ``MIDAS_PSMNET``, ``MIDAS_GWCNET`` and/or ``MIDAS_PCWNET`` name checkouts at the
pinned commits (see ``tests/test_adapters_upstream.py``, whose data set, cache, stand-ins and
driver are reused). Each refused flag combination runs the patched ``main.py`` (its module level:
arguments, data, model) and must end with exit status 2 and the message, before the driver gets
to build a batch.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_adapters_upstream import (
    _DRIVER,
    MAXDISP,
    ROOT,
    _apply,
    _checkout,
    _flags,
    _write_stubs,
    make_dataset,
)

pytestmark = pytest.mark.filterwarnings("ignore")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The synthetic data set (both layouts) and its one cache."""
    return make_dataset(tmp_path_factory)


def _main(tmp: Path, repo: Path, flags: list[str]) -> subprocess.CompletedProcess[str]:
    import json

    driver = tmp / "driver.py"
    driver.write_text(_DRIVER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp / "stubs"), str(ROOT)]), "OMP_NUM_THREADS": "2"}
    return subprocess.run(
        [sys.executable, str(driver), str(repo), "batch", str(tmp / "b.pt"), "1", json.dumps(flags), "patched"],
        capture_output=True, text=True, env=env, timeout=600,
    )


def _check(name: str, repo: Path, data: Path, cache: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    where = ["--datapath", str(data)] if name == "psmnet" else ["--trainlist", str(data / "train.txt")]
    return subprocess.run(
        [sys.executable, "-m", "midas_loss.adapters", "check", name, str(repo), "--midas-cache", str(cache), *where, *extra],
        capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=600,
    )


@pytest.mark.parametrize(
    ("name", "env"),
    [("psmnet", "MIDAS_PSMNET"), ("gwcnet", "MIDAS_GWCNET"), ("pcwnet", "MIDAS_PCWNET")],
)
def test_refused_before_the_first_step(name: str, env: str, tmp_path: Path, dataset: tuple[Path, Path]) -> None:
    data, cache = dataset
    repo = tmp_path / name
    shutil.copytree(_checkout(env), repo, symlinks=True)
    _write_stubs(tmp_path / "stubs")
    _apply(name, repo)
    base = [*_flags(name, data, tmp_path), "--cpu"]
    empty = tmp_path / "empty_cache"
    empty.mkdir()
    midas = ["--loss", "midas", "--midas-cache", str(cache)]
    cases = [
        (["--loss", "midas"], "--loss midas: expected --midas-cache DIR"),
        (["--loss", "laplacian", "--midas-cache", str(cache)], "--midas-cache: only --loss midas reads it"),
        ([*midas, "--preset", "official"], "--preset: expected 'paper', the preset of the cached targets"),
        ([*midas, "--maxdisp", "32"], f"--maxdisp: expected the {MAXDISP} disparity bins the cache was generated for"),
        (["--loss", "midas", "--midas-cache", str(empty)], "1 of 1 have none"),
        (["--loss", "adl", "--midas-cache", str(cache)], "--midas-cache: --loss adl builds its target from each crop's label"),
        (["--loss", "distill", "--distill-method", "kd"], "--loss distill: expected --midas-online ENSEMBLE_SPEC (it trains on dense targets"),
        (["--loss", "distill", "--midas-online", "e.py:m"], "--loss distill: expected --distill-method {kd,average,entropy,confidence}"),
        (["--distill-method", "kd"], "--distill-method: only --loss distill uses it, got --loss smoothl1"),
    ]
    if name == "psmnet":
        cases += [
            (["--model", "basic", "--estimator", "dme"], "--model basic: the adapter captures the stacked-hourglass network"),
            (["--savemodel", str(tmp_path / "missing")], "--savemodel: PSMNet saves a checkpoint there after every epoch"),
        ]
    else:
        cases.append(([*midas, "--dataset", "kitti"], "--dataset: --loss midas reads the cached targets in the sceneflow"))
    for flags, expect in cases:
        r = _main(tmp_path, repo, base + flags)
        assert r.returncode == 2 and expect in r.stderr, (flags, r.stdout[-2000:], r.stderr[-2000:])
        assert '"ok"' not in r.stdout
    # the same verdicts without training; the one cache (generated from the GwcNet-layout list)
    # serves PSMNet's walk over frames_cleanpass + frames_disparity too
    ok = _check(name, repo, data, cache, "--maxdisp", str(MAXDISP))
    assert ok.returncode == 0 and "1 training samples, all cached" in ok.stdout, ok.stdout + ok.stderr
    bad = _check(name, repo, data, cache, "--maxdisp", "32")
    assert bad.returncode == 2 and "got --maxdisp 32" in bad.stdout
