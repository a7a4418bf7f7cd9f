"""Caches know their target algorithm (midas_loss/io/algorithm.py), end to end.

One tiny SceneFlow-layout data set (tests/_openstereo.py: two 24x48 pairs) gets a real cache from
``midas-loss generate``; then its metadata is rewritten to look like a file of midas-loss
0.1.0.dev0 (no ``target_algorithm``, the old package version), and every reader of the cache
must refuse it, naming the fix: ``generate`` when resuming, ``python -m midas_loss.adapters
check``, the patched ``main.py``'s start-up check and the OpenStereo plug-in's start-up.
``--overwrite`` regenerates it with the current version.
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import _openstereo as T
import pytest
import torch

from midas_loss._version import __version__
from midas_loss.adapters import gwcnet
from midas_loss.adapters.patching import main as adapters_main
from midas_loss.cli import main as cli_main
from midas_loss.io import load_target, read_metadata, save_target, write_filelist
from midas_loss.io.algorithm import (
    ALGORITHM_CHANGES,
    ALGORITHM_KEY,
    TARGET_ALGORITHM,
    algorithm_problem,
    current_algorithm,
)
from midas_loss.presets import PRESETS

D = 8
#: What every refusal of an old paper-preset file says (the fix, and how much it changes).
OLD = "written by midas-loss 0.1.0.dev0 with target algorithm 1 of the paper preset"
FIX = "before midas-loss 0.1.0.dev1 fixed the paper preset's one-bin modes"
SHARE = "about 5% of the pixels of noisy ensembles can differ"

ENSEMBLE = f'''
import torch
from torch import nn

class Member(nn.Module):
    """A fixed random 3x3 convolution of both images, softmax over {D} bins."""

    def __init__(self, seed):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.conv = nn.Conv2d(6, {D}, 3, padding=1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=g))
            self.conv.bias.zero_()

    def forward(self, left, right):
        return (self.conv(torch.cat((left, right), 1)) * 2.0).softmax(1)

def ensemble():
    return [Member(1), Member(2)]
'''


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("algorithm")
    root = tmp / "SceneFlow"
    lines = T.write_sceneflow(root)
    (tmp / "ensemble.py").write_text(ENSEMBLE)
    gwc = tmp / "GwcNet"  # a checkout as far as `adapters check gwcnet` reads it: its train list
    (gwc / "filenames").mkdir(parents=True)
    write_filelist(gwc / "filenames" / "sceneflow_train.txt", [tuple(ln.split()) for ln in lines])
    return {"tmp": tmp, "root": root, "gwcnet": gwc, "spec": tmp / "ensemble.py"}


def _generate(data: dict[str, Path], out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    args = ["generate", "--list", str(data["root"] / T.SPLIT), "--root", str(data["root"]), "--out", str(out),
            "--ensemble", f"{data['spec']}:ensemble", "--workers", "0", "--no-progress",
            "--target-device", "device", *extra]
    capsys.readouterr()
    rc = cli_main(args)
    return rc, capsys.readouterr().err


def _files(out: Path) -> list[Path]:
    return sorted(out.rglob("*.npz"))


def _make_old(path: Path) -> None:
    """Rewrite a file's metadata as midas-loss 0.1.0.dev0 wrote it (same targets)."""
    meta = read_metadata(path)
    del meta["settings"][ALGORITHM_KEY]
    meta["package_version"] = "0.1.0.dev0"
    save_target(path, load_target(path), meta, dtype=meta["settings"]["dtype"])


@pytest.fixture(scope="module")
def fresh(data: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache written by this package (copy it before changing it)."""
    out = tmp_path_factory.mktemp("fresh") / "cache"
    rc = cli_main(["generate", "--list", str(data["root"] / T.SPLIT), "--root", str(data["root"]), "--out",
                   str(out), "--ensemble", f"{data['spec']}:ensemble", "--workers", "0", "--no-progress",
                   "--target-device", "device"])
    assert rc == 0 and len(_files(out)) == 2
    return out


def _copy(fresh: Path, tmp_path: Path) -> Path:
    out = tmp_path / "cache"
    shutil.copytree(fresh, out)
    return out


def test_the_rule() -> None:
    assert set(TARGET_ALGORITHM) == set(PRESETS)
    for preset, version in TARGET_ALGORITHM.items():  # every raise says what it fixed
        assert all((preset, v) in ALGORITHM_CHANGES for v in range(2, version + 1))
        assert current_algorithm(preset) == version
    assert current_algorithm("other") is None and current_algorithm(None) is None
    old = {"package_version": "0.1.0.dev0", "settings": {"preset": "paper"}}
    why = algorithm_problem(old)
    assert why is not None and why.startswith(OLD) and FIX in why and why.endswith(SHARE)
    assert algorithm_problem({"settings": {"preset": "paper", ALGORITHM_KEY: 1}}) == why.replace(
        "midas-loss 0.1.0.dev0", "midas-loss"
    )
    # the official preset's algorithm did not change: its files without the field are current
    assert algorithm_problem({"settings": {"preset": "official"}}) is None
    for preset, version in TARGET_ALGORITHM.items():
        assert algorithm_problem({"settings": {"preset": preset, ALGORITHM_KEY: version}}) is None
    newer = algorithm_problem({"settings": {"preset": "paper", ALGORITHM_KEY: 3}})
    assert newer == f"written by midas-loss with target algorithm 3 of the paper preset, newer than the 2 that midas-loss {__version__} builds"
    for bad in (True, "2", 0, 2.0):
        assert "unknown target algorithm" in algorithm_problem({"settings": {"preset": "paper", ALGORITHM_KEY: bad}})
    # what cannot be told is left to the callers: no metadata, no settings, no versioned preset
    for meta in (None, {}, {"num_bins": 8}, {"settings": {"preset": None}}, {"settings": "x"}):
        assert algorithm_problem(meta) is None


def test_generate_refuses_old_files_and_overwrite_regenerates_them(
    data: dict[str, Path], fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _copy(fresh, tmp_path)
    files = _files(out)
    for f in files:
        meta = read_metadata(f)
        assert meta["settings"][ALGORITHM_KEY] == TARGET_ALGORITHM["paper"] == 2
        assert meta["package_version"] == __version__
    targets = [load_target(f) for f in files]
    rc, err = _generate(data, out, capsys)
    assert rc == 0 and "0 done, 2 skipped, 0 failed" in err  # current files are kept
    _make_old(files[0])
    old_bytes = files[0].read_bytes()
    rc, err = _generate(data, out, capsys)
    assert rc == 2
    assert f"1 existing cache file(s) were written with other settings or without metadata (1 such as {files[0]}: {OLD}, {FIX}" in err
    assert SHARE in err and "--overwrite" in err
    assert files[0].read_bytes() == old_bytes  # refused: nothing written
    rc, err = _generate(data, out, capsys, "--overwrite")
    assert rc == 0 and "2 done, 0 skipped, 0 failed" in err
    for f, want in zip(_files(out), targets, strict=True):
        meta = read_metadata(f)
        assert meta["settings"][ALGORITHM_KEY] == 2 and meta["package_version"] == __version__
        assert torch.equal(load_target(f), want)
    # another setting and an old algorithm: both reasons are named
    _make_old(files[1])
    rc, err = _generate(data, out, capsys, "--radius", "2")
    assert rc == 2 and f"1 such as {files[1]}: differ in hparams and {OLD}, {FIX}" in err
    assert f"1 such as {files[0]}: differ in hparams;" in err


def test_old_official_files_are_still_current(data: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "official"
    rc, _ = _generate(data, out, capsys, "--preset", "official")
    assert rc == 0
    for f in _files(out):
        assert read_metadata(f)["settings"][ALGORITHM_KEY] == TARGET_ALGORITHM["official"] == 1
        meta = read_metadata(f)
        del meta["settings"][ALGORITHM_KEY]
        meta["package_version"] = "0.1.0.dev0"
        save_target(f, load_target(f), meta, dtype="float16")
    rc, err = _generate(data, out, capsys, "--preset", "official")
    assert rc == 0 and "0 done, 2 skipped, 0 failed" in err


def test_adapters_check_and_start_up_refuse_old_files(
    data: dict[str, Path], fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _copy(fresh, tmp_path)
    check = ["check", "gwcnet", str(data["gwcnet"]), "--midas-cache", str(out), "--maxdisp", str(D)]
    capsys.readouterr()
    assert adapters_main(check) == 0
    assert "2 training samples, all cached" in capsys.readouterr().out
    for f in _files(out):
        _make_old(f)
    assert adapters_main(check) == 2
    printed = capsys.readouterr().out
    assert f"--midas-cache: expected targets of this midas-loss's target algorithm, but 2 cache file(s) were {OLD}, {FIX}" in printed
    assert SHARE in printed and f"--out {out} --overwrite" in printed
    # the patched main.py's start-up check: the same refusal, handed to parser.error
    lines = (data["root"] / T.SPLIT).read_text().split("\n")
    disparities = [ln.split()[2] for ln in lines if ln]
    args = argparse.Namespace(midas_cache=str(out), maxdisp=D, preset="paper")
    messages: list[str] = []
    with pytest.raises(ValueError, match="the cache does not fit this run"):
        gwcnet.check_cache(args, disparities, error=messages.append)
    assert FIX in messages[0]
    rc, _ = _generate(data, out, capsys, "--overwrite")
    assert rc == 0
    assert adapters_main(check) == 0
    assert gwcnet.check_cache(args, disparities, echo=lambda m: None).problems() == []


def _openstereo_trainer(data: dict[str, Path], cache: Path) -> object:
    """OpenStereo's trainer for GwcNet with the ``MIDAS:`` section on ``cache`` (the fake tree)."""
    from midas_loss.openstereo.train import prepare

    T.use_tree(T.FAKE_TREE)
    cfg = T.write_config(data["tmp"] / "gwc.yaml", "GwcNet", data["root"], max_disp=D, midas={"CACHE_DIR": str(cache)})
    prepare(str(T.FAKE_TREE), str(cfg), force=True, cpu=True, data_paths={"SceneFlowDataset": str(data["root"])})
    return T.build_trainer(cfg, data["root"])[0]


def test_openstereo_start_up_refuses_old_files(
    data: dict[str, Path], fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _copy(fresh, tmp_path)
    for f in _files(out):
        _make_old(f)
    try:
        with pytest.raises(ValueError, match=r"MIDAS\.CACHE_DIR: expected targets of this midas-loss.s target algorithm") as info:
            _openstereo_trainer(data, out)
        assert f"{OLD}, {FIX}" in str(info.value) and SHARE in str(info.value)
        assert str(info.value).endswith("--overwrite")
        rc, _ = _generate(data, out, capsys, "--overwrite")
        assert rc == 0
        trainer = _openstereo_trainer(data, out)
        assert type(trainer).__name__.startswith("Midas")
    finally:
        T.leave_tree(T.FAKE_TREE)


def test_reasons_are_added_up_over_the_ranks(fresh: Path, tmp_path: Path) -> None:
    from midas_loss.offline.resume import scan_cache

    out = _copy(fresh, tmp_path)
    files = _files(out)
    for f in files:
        _make_old(f)
    settings = read_metadata(fresh / files[0].relative_to(out))["settings"]

    class TwoRanks:  # rank 1 found what rank 0 found
        rank, world = 0, 2

        def gather(self, obj: object) -> list[object]:
            return [obj, obj]

    with pytest.raises(ValueError, match=r"^out: 4 existing cache file\(s\) .* \(4 such as " + re.escape(f"{files[0]}: {OLD}, {FIX}")):
        scan_cache([(0, str(files[0])), (1, str(files[1]))], settings, TwoRanks(), overwrite=False, verify="quick")  # type: ignore[arg-type]
    kept = scan_cache([(0, str(fresh / files[0].relative_to(out)))], settings, TwoRanks(), overwrite=False, verify="full")  # type: ignore[arg-type]
    assert (kept.todo, kept.skipped, kept.todo_all_ranks) == ([], 1, 0)
