"""``python -m midas_loss.adapters apply|revert|status`` on temporary git repositories."""

from __future__ import annotations

import dataclasses
import subprocess
from pathlib import Path

import pytest

from midas_loss.adapters import patching
from midas_loss.adapters.patching import (
    REPOSITORIES,
    apply_patches,
    main,
    patch_files,
    revert_patches,
)

ORIGINAL = b"import torch\r\n\r\ndef loss(x):\r\n    return x.sum()\r\n"
PATCHED = b"import torch\r\n\r\ndef loss(x, midas=None):\r\n    return x.sum()\r\n"


def _git(repo: Path, *args: str) -> str:
    r = subprocess.run(
        ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", "-c", "core.autocrlf=false", *args],
        capture_output=True, text=True, check=True,
    )
    return r.stdout.strip()


@pytest.fixture()
def fake(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, str]:
    """A git repository with a CRLF file, its commit pinned for 'pcwnet', and a patch dir."""
    repo = tmp_path / "up"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "main.py").write_bytes(ORIGINAL)
    (repo / "lf.py").write_bytes(b"a = 1\n")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "init")
    head = _git(repo, "rev-parse", "HEAD")
    (repo / "main.py").write_bytes(PATCHED)
    (repo / "lf.py").write_bytes(b"a = 2\n")
    diff = subprocess.run(["git", "-C", str(repo), "diff"], capture_output=True, check=True).stdout
    _git(repo, "checkout", "-q", "--", ".")
    patches = tmp_path / "patches" / "pcwnet"
    patches.mkdir(parents=True)
    (patches / "0001.patch").write_bytes(diff)
    monkeypatch.setenv("MIDAS_ADAPTERS_DIR", str(tmp_path / "patches"))
    fake_entry = dataclasses.replace(
        REPOSITORIES["pcwnet"], github="fake/PCWNet", commit=head, flags=("--loss X",)
    )
    monkeypatch.setitem(REPOSITORIES, "pcwnet", fake_entry)
    return repo, head


def test_apply_status_revert_roundtrip(fake: tuple[Path, str], capsys: pytest.CaptureFixture[str]) -> None:
    repo, head = fake
    assert patching.status("pcwnet", str(repo)) == "not applied"
    assert main(["apply", "pcwnet", str(repo)]) == 0
    out = capsys.readouterr().out
    assert "applied 1 patch file(s)" in out and head[:12] in out and "--loss X" in out
    assert (repo / "main.py").read_bytes() == PATCHED  # CRLF kept
    assert (repo / "lf.py").read_bytes() == b"a = 2\n"
    assert patching.status("pcwnet", str(repo)) == "applied"
    assert main(["status", "pcwnet", str(repo)]) == 0
    assert main(["apply", "pcwnet", str(repo)]) == 2
    assert "already applied" in capsys.readouterr().err
    assert main(["revert", "pcwnet", str(repo)]) == 0
    assert (repo / "main.py").read_bytes() == ORIGINAL
    assert main(["revert", "pcwnet", str(repo)]) == 2
    assert "are not applied" in capsys.readouterr().err


def test_wrong_commit_is_named_and_force_accepts_it(fake: tuple[Path, str]) -> None:
    repo, head = fake
    (repo / "other.txt").write_text("x")
    _git(repo, "add", "other.txt")
    _git(repo, "commit", "-q", "-m", "later")
    new = _git(repo, "rev-parse", "HEAD")
    with pytest.raises(ValueError, match=f"pinned commit {head}, found {new}"):
        apply_patches("pcwnet", str(repo), echo=lambda s: None)
    apply_patches("pcwnet", str(repo), force=True, echo=lambda s: None)
    revert_patches("pcwnet", str(repo), force=True, echo=lambda s: None)


def test_conflict_is_reported_by_git_apply_check(fake: tuple[Path, str]) -> None:
    repo, _ = fake
    (repo / "main.py").write_bytes(b"something else\r\n")
    with pytest.raises(ValueError, match="git apply --check failed"):
        apply_patches("pcwnet", str(repo), echo=lambda s: None)
    assert patching.status("pcwnet", str(repo)) == "conflicts"
    assert (repo / "main.py").read_bytes() == b"something else\r\n"  # untouched


def test_not_a_checkout(tmp_path: Path, fake: tuple[Path, str]) -> None:
    plain = tmp_path / "plain"
    plain.mkdir()
    with pytest.raises(ValueError, match="is not a git checkout"):
        apply_patches("pcwnet", str(plain), echo=lambda s: None)
    with pytest.raises(ValueError, match="is not a folder"):
        apply_patches("pcwnet", str(tmp_path / "missing"), echo=lambda s: None)
    sub = fake[0] / "sub"
    sub.mkdir()
    with pytest.raises(ValueError, match="expected the top folder"):
        apply_patches("pcwnet", str(sub), echo=lambda s: None)
    with pytest.raises(ValueError, match="repo: expected one of"):
        patch_files("monodepth")


def test_shipped_patches_are_well_formed() -> None:
    """The real patch files parse, touch the expected files, and PCWNet's keep its CRLF."""
    root = Path(patching.__file__).resolve().parents[2] / "adapters"
    expected = {
        "psmnet": {"main.py", "dataloader/SecenFlowLoader.py"},
        "gwcnet": {"main.py", "datasets/sceneflow_dataset.py"},
        "pcwnet": {"main.py", "datasets/sceneflow_dataset.py", "datasets/flow_transforms.py"},
    }
    for name, files in expected.items():
        (patch,) = sorted((root / name).glob("*.patch"))
        stat = subprocess.run(["git", "apply", "--numstat", str(patch)], capture_output=True, text=True, check=True)
        touched = {line.split("\t")[2] for line in stat.stdout.splitlines()}
        assert touched == files
        data = patch.read_bytes()
        assert b"--loss" in data and b"smoothl1" in data and b"--midas-cache" in data and b"--estimator" in data
        body = [ln for ln in data.split(b"\n") if ln[:1] in (b"+", b"-", b" ") and not ln.startswith((b"+++", b"---"))]
        crlf = all(ln.endswith(b"\r") for ln in body if ln[1:])
        assert crlf == (name == "pcwnet")
    assert "*.patch -text" in (root / ".gitattributes").read_text()


def test_module_runs_as_a_script(tmp_path: Path) -> None:
    import os
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MIDAS_ADAPTERS_DIR"}
    r = subprocess.run(
        [sys.executable, "-m", "midas_loss.adapters", "status", "psmnet", str(tmp_path / "nope")],
        capture_output=True, text=True, env=env,
    )
    assert r.returncode == 2 and "is not a folder" in r.stderr
