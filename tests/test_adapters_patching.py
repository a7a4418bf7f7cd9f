"""``python -m midas_loss.adapters apply|revert|status`` on temporary git repositories: the round trip,
local changes, partial and conflicting applies, where the patches are found, and the shipped patches
applied to their pre-images."""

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

TAIL = b"\r\n# one\r\n# two\r\n# three\r\n# four\r\nTAIL = 0\r\n"  # far enough from the hunk to edit
ORIGINAL = b"import torch\r\n\r\ndef loss(x):\r\n    return x.sum()\r\n" + TAIL
PATCHED = b"import torch\r\n\r\ndef loss(x, midas=None):\r\n    return x.sum()\r\n" + TAIL
EDITED = TAIL.replace(b"TAIL = 0", b"TAIL = 1")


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


# --------------------------------------------------------------------------- local changes


def _edit(path: Path, old: bytes, new: bytes) -> None:
    data = path.read_bytes()
    assert old in data
    path.write_bytes(data.replace(old, new))


def test_apply_refuses_local_changes_and_force_patches_on_top(
    fake: tuple[Path, str], capsys: pytest.CaptureFixture[str]
) -> None:
    repo, _ = fake
    _edit(repo / "main.py", TAIL, EDITED)
    st = patching.patch_state("pcwnet", str(repo))
    assert (st.state, st.upstream, st.local_changes) == ("not applied", ("lf.py", "main.py"), ("main.py",))
    assert main(["status", "pcwnet", str(repo)]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "not applied", "local changes beyond the pinned commit: main.py"
    ]
    assert main(["apply", "pcwnet", str(repo)]) == 2
    err = capsys.readouterr().err
    assert "local changes in files the pcwnet patches edit: main.py" in err and "--force" in err
    assert (repo / "lf.py").read_bytes() == b"a = 1\n"  # nothing written
    assert main(["apply", "pcwnet", str(repo), "--force"]) == 0
    assert "kept the local changes in main.py" in capsys.readouterr().out
    assert (repo / "main.py").read_bytes() == PATCHED.replace(TAIL, EDITED)
    st = patching.patch_state("pcwnet", str(repo))
    assert (st.state, st.applied, st.local_changes) == ("applied", ("lf.py", "main.py"), ("main.py",))
    assert st.lines() == ["applied", "local changes beyond the patch: main.py"]
    revert_patches("pcwnet", str(repo), echo=print)
    assert "kept the local changes in main.py" in capsys.readouterr().out
    assert (repo / "main.py").read_bytes() == ORIGINAL.replace(TAIL, EDITED)
    assert (repo / "lf.py").read_bytes() == b"a = 1\n"


def test_status_lists_local_changes_after_apply_and_ignores_timestamps(fake: tuple[Path, str]) -> None:
    import os

    repo, _ = fake
    apply_patches("pcwnet", str(repo), echo=lambda s: None)
    os.utime(repo / "main.py", (1, 1))  # same content, new timestamps: no local change
    assert patching.patch_state("pcwnet", str(repo)).lines() == ["applied"]
    (repo / "lf.py").write_bytes(b"a = 2\n")  # rewritten with the patched content
    assert patching.patch_state("pcwnet", str(repo)).local_changes == ()
    _edit(repo / "main.py", TAIL, EDITED)
    assert patching.patch_state("pcwnet", str(repo)).local_changes == ("main.py",)
    _git(repo, "add", "main.py")  # staged changes count as well
    assert patching.patch_state("pcwnet", str(repo)).local_changes == ("main.py",)


def test_revert_restores_a_partial_apply(fake: tuple[Path, str], capsys: pytest.CaptureFixture[str]) -> None:
    repo, _ = fake
    (patch,) = patch_files("pcwnet")
    _git(repo, "apply", "--include=lf.py", str(patch))  # as if the apply stopped after one file
    st = patching.patch_state("pcwnet", str(repo))
    assert (st.state, st.applied, st.upstream) == ("partially applied", ("lf.py",), ("main.py",))
    assert main(["status", "pcwnet", str(repo)]) == 0
    assert capsys.readouterr().out.splitlines() == ["partially applied", "applied to: lf.py", "not applied to: main.py"]
    with pytest.raises(ValueError, match=r"partially applied .* run `python -m midas_loss\.adapters revert"):
        apply_patches("pcwnet", str(repo), echo=lambda s: None)
    assert main(["revert", "pcwnet", str(repo)]) == 0
    assert "reverted the pcwnet patches in lf.py" in capsys.readouterr().out
    assert (repo / "main.py").read_bytes() == ORIGINAL and (repo / "lf.py").read_bytes() == b"a = 1\n"
    assert patching.status("pcwnet", str(repo)) == "not applied"


def test_revert_names_the_files_to_restore_by_hand(
    fake: tuple[Path, str], capsys: pytest.CaptureFixture[str]
) -> None:
    repo, _ = fake
    apply_patches("pcwnet", str(repo), echo=lambda s: None)
    _edit(repo / "main.py", b"midas=None", b"other=None")  # an edit inside the patched hunk
    st = patching.patch_state("pcwnet", str(repo))
    assert (st.state, st.applied, st.conflicts) == ("conflicts", ("lf.py",), ("main.py",))
    assert "conflicting local changes (neither upstream nor patched): main.py" in st.lines()
    assert main(["revert", "pcwnet", str(repo)]) == 2
    captured = capsys.readouterr()
    assert "reverted the pcwnet patches in lf.py" in captured.out
    hint = f"git -C {repo} checkout HEAD -- main.py"
    assert "main.py in" in captured.err and hint in captured.err
    assert (repo / "lf.py").read_bytes() == b"a = 1\n"
    assert b"other=None" in (repo / "main.py").read_bytes()  # the user's file is left alone
    with pytest.raises(ValueError, match=r"git apply --check failed.*local changes in main\.py conflict"):
        apply_patches("pcwnet", str(repo), force=True, echo=lambda s: None)
    subprocess.run(hint.split(), check=True)  # the command the message gives
    assert patching.status("pcwnet", str(repo)) == "not applied"
    assert (repo / "main.py").read_bytes() == ORIGINAL


def test_patch_dir_sources(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MIDAS_ADAPTERS_DIR", raising=False)
    packaged = Path(patching.__file__).resolve().parent / "patches"
    checkout = Path(patching.__file__).resolve().parents[2] / "adapters"
    assert patching.patch_dir() == (packaged if packaged.is_dir() else checkout)
    monkeypatch.setenv("MIDAS_ADAPTERS_DIR", str(tmp_path))
    assert patching.patch_dir() == tmp_path
    with pytest.raises(ValueError, match="repo: no patch files under"):
        patch_files("psmnet")
    monkeypatch.setenv("MIDAS_ADAPTERS_DIR", str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="MIDAS_ADAPTERS_DIR: expected a folder"):
        patch_files("psmnet")


# --------------------------------------------------------------------------- the shipped patches


def preimages(patch: bytes) -> dict[str, bytes]:
    """Files the unified diff ``patch`` applies to: each hunk's old lines at its old line number,
    filler lines between (enough for ``git apply``, which anchors hunks without context at the
    start or the end of the file)."""
    files: dict[str, list[bytes]] = {}
    lines: list[bytes] = []
    old = new = 0
    last = b""
    for raw in patch.split(b"\n")[:-1]:
        if old or new:  # inside a hunk
            kind, text = raw[:1], raw[1:] + b"\n"
            if kind == b"\\":  # "\ No newline at end of file" for the line before
                if last in (b" ", b"-"):
                    lines[-1] = lines[-1][:-1]
                continue
            if kind in (b" ", b"-"):
                lines.append(text)
                old -= 1
            new -= kind in (b" ", b"+")
            last = kind
        elif raw.startswith(b"diff --git "):
            lines = files.setdefault(raw.split(b" a/", 1)[1].split(b" b/", 1)[0].decode(), [])
        elif raw.startswith(b"@@ "):
            o, n = raw.split(b" ")[1:3]
            start, _, count = o[1:].partition(b",")
            old, new = int(count or 1), int(n[1:].partition(b",")[2] or 1)
            lines += [b"# filler\n"] * (int(start) - 1 - len(lines))
    return {k: b"".join(v) for k, v in files.items()}


def upstream_fake(root: Path, patch: Path) -> Path:
    """A git repository at ``root`` holding the pre-images of ``patch`` (committed)."""
    root.mkdir(parents=True)
    _git(root, "init", "-q")
    for rel, data in preimages(patch.read_bytes()).items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    _git(root, "add", ".")
    _git(root, "commit", "-q", "-m", "upstream")
    return root


@pytest.mark.parametrize("name", sorted(REPOSITORIES))
def test_shipped_patches_apply_and_revert(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MIDAS_ADAPTERS_DIR", raising=False)
    (patch,) = patch_files(name)
    repo = upstream_fake(tmp_path / name, patch)
    before = {p: p.read_bytes() for p in repo.rglob("*.py")}
    with pytest.raises(ValueError, match="pinned commit"):
        apply_patches(name, str(repo), echo=lambda s: None)
    apply_patches(name, str(repo), force=True, echo=lambda s: None)
    assert patching.status(name, str(repo)) == "applied"
    assert all(p.read_bytes() != data for p, data in before.items())
    revert_patches(name, str(repo), force=True, echo=lambda s: None)
    assert {p: p.read_bytes() for p in repo.rglob("*.py")} == before
