"""Several ``midas-loss generate`` processes on one ``--out`` share the work (per-image claims).

Real processes (``python -m midas_loss generate``), tiny lists. A process is held in the middle
of its run, deterministically and without timing, holding one image's claim: in the ensemble's
loop by a member that waits for a file at that image, in ADL's label-only loop by making that
sample's disparity a FIFO, whose reader blocks until the process is killed. Checked: every image is built exactly once (the members' per-image log and
the files' identity), every file verifies, the summaries' counts add up and name the other
process, a killed run's claims and temporaries are taken over by the rerun, and no claim
file is left. In-process: a live claim and its temporaries are left alone, a dead one is taken
over, a live run with other settings stops the later one, and a file system without locks
turns claims off.
"""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("PIL")
if not hasattr(os, "mkfifo"):
    pytest.skip("needs os.mkfifo (POSIX)", allow_module_level=True)

from test_generate import (
    ENSEMBLE_SOURCE,
    REPO,
    cache_files,
    generate_args,
    make_dataset,
)
from test_generate_adl import NUM_BINS as ADL_BINS
from test_generate_adl import adl_labels

from midas_loss.adl import ADLTarget
from midas_loss.io import write_pfm
from midas_loss.io.cache import verify_target
from midas_loss.offline import claims as claims_mod
from midas_loss.offline.claims import ClaimBook, ClaimedSamples, claim_path
from midas_loss.offline.generate import generate_targets

N = 8  # images
K = 3  # the held image; images 0..K-1 are written before it

#: test_generate's tiny members, and an ensemble whose first member waits at the
#: MIDAS_TEST_GATE_AT-th image until the file MIDAS_TEST_GATE exists.
GATED_SOURCE = ENSEMBLE_SOURCE + """
import time
_seen = [0]

class Gate(nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, left, right):
        _seen[0] += 1
        at, go = os.environ.get("MIDAS_TEST_GATE_AT"), os.environ.get("MIDAS_TEST_GATE")
        if at and go and _seen[0] == int(at):
            while not os.path.exists(go):
                time.sleep(0.05)
        return self.inner(left, right)

def gated_ensemble():
    return [Gate(CoordMember(NB)), CoordMember(NB)]
""".replace("NB", "24")
SIZE = (12, 16)
TIMEOUT = 180.0  # seconds, for anything a loaded 2-core machine might be slow at


def _env(**extra: str) -> dict[str, str]:
    return dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        **extra,
    )


def _cmd(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "midas_loss", *args]


def _outputs(out: Path) -> list[Path]:
    return [p for p in cache_files(out) if not p.name.startswith(".")]


def _leftovers(out: Path) -> list[Path]:
    return [p for p in cache_files(out) if p.name.startswith(".")]


def _hold(root: Path, lst: Path, index: int) -> tuple[Path, bytes]:
    """Turn sample ``index``'s disparity into a FIFO; returns it and the file's bytes."""
    disp = root / lst.read_text().splitlines()[1 + index].split()[2]
    data = disp.read_bytes()
    disp.unlink()
    os.mkfifo(disp)
    return disp, data


def _wait_for_files(proc: subprocess.Popen, out: Path, n: int) -> None:
    """Wait until ``out`` holds ``n`` cache files (the process is then held at the FIFO)."""
    deadline = time.monotonic() + TIMEOUT
    while len(_outputs(out)) < n:
        if proc.poll() is not None:
            raise AssertionError(f"the first run ended early ({proc.returncode}): {proc.communicate()[1]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"no {n} files after {TIMEOUT} s: {proc.communicate()[1]}")
        time.sleep(0.1)


def _counts(stderr: str) -> tuple[int, int, int, int, int]:
    """``(total, done, skipped, failed, claimed elsewhere)`` of a run's summary."""
    m = re.search(r"images: (\d+) total, (\d+) done, (\d+) skipped, (\d+) failed(?:, (\d+) claimed elsewhere)?", stderr)
    assert m, stderr
    return tuple(int(g or 0) for g in m.groups())  # type: ignore[return-value]


def _all_verify(out: Path) -> None:
    files = _outputs(out)
    assert len(files) == N
    for f in files:
        verify_target(f, full=True)


def test_two_processes_share_the_work(tmp_path: Path) -> None:
    """The ensemble's loop (members, then the target in order): two runs at once."""
    root = tmp_path / "data"
    lst = make_dataset(root, n=N, size=SIZE)
    (root / "gated.py").write_text(GATED_SOURCE)
    spec = f"{root / 'gated.py'}:gated_ensemble"
    out, log, go = tmp_path / "out", tmp_path / "log", tmp_path / "go"
    log.mkdir()
    args = generate_args(lst, root, out, spec, "--workers", "0", "--no-progress", "--target-device", "device")
    env = _env(MIDAS_TEST_LOG=str(log))  # each CoordMember call logs the digest of its image
    held = dict(env, MIDAS_TEST_GATE_AT=str(K + 1), MIDAS_TEST_GATE=str(go))
    first = subprocess.Popen(_cmd(args), env=held, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_files(first, out, K)
        # the second run, while the first holds image K: it takes the rest
        second = subprocess.run(_cmd(args), env=env, capture_output=True, text=True, timeout=TIMEOUT)
        assert second.returncode == 0, second.stderr
        assert _counts(second.stderr) == (N, N - K - 1, K, 0, 1)
        assert f"1 to pid {first.pid} on " in second.stderr and f"kill -0 {first.pid}" in second.stderr
        assert first.poll() is None  # still held
        go.touch()  # let the first run go on: the rest was written meanwhile
        _, err = first.communicate(timeout=TIMEOUT)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 0, err
    assert _counts(err) == (N, K + 1, 0, 0, N - K - 1)
    assert f"{N - K - 1} written meanwhile by another process" in err
    digests = Counter((log / "rank0.txt").read_text().split())
    assert len(digests) == N and set(digests.values()) == {2}  # each image through both members once
    _all_verify(out)
    assert _leftovers(out) == []
    # the files are those of one process alone
    ref = tmp_path / "ref"
    s = generate_targets(lst, ref, spec, root=root, target_device="device", progress=False, log=lambda m: None)
    assert (s.done, s.claimed_elsewhere) == (N, 0)
    assert [f.read_bytes() for f in _outputs(out)] == [f.read_bytes() for f in _outputs(ref)]


def _adl_data(root: Path) -> Path:
    lst = make_dataset(root, n=N, size=SIZE)
    rng = np.random.default_rng(5)
    for line in lst.read_text().splitlines()[1:]:
        write_pfm(root / line.split()[2], adl_labels(rng, SIZE))
    return lst


def test_a_killed_run_leaves_nothing_stuck(tmp_path: Path) -> None:
    """ADL's label-only loop: killed (SIGKILL) while it holds claims, then rerun."""
    root = tmp_path / "data"
    lst = _adl_data(root)
    fifo, data = _hold(root, lst, K)
    out = tmp_path / "out"
    args = ["generate", "--list", str(lst), "--root", str(root), "--out", str(out), "--target", "adl",
            "--num-bins", str(ADL_BINS), "--workers", "0", "--no-progress"]
    first = subprocess.Popen(_cmd(args), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_files(first, out, K)
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate()
    written = {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in _outputs(out)}
    assert len(written) == K
    stale = [f for f in _leftovers(out) if f.name.endswith(".claim")]
    held = claim_path(str(out / lst.read_text().splitlines()[1 + K].split()[2].replace(".pfm", ".npz")))
    assert Path(held) in stale  # the killed run held image K
    assert json.loads(Path(held).read_text())["pid"] == first.pid
    nxt = Path(str(out / lst.read_text().splitlines()[2 + K].split()[2].replace(".pfm", ".npz")))
    tmp = nxt.parent / f".{nxt.name}.x1y2z3.tmp"  # what a writer killed in the middle leaves
    tmp.write_bytes(b"partial")
    fifo.unlink()
    fifo.write_bytes(data)
    second = subprocess.run(_cmd(args), env=_env(), capture_output=True, text=True, timeout=TIMEOUT)
    assert second.returncode == 0, second.stderr
    assert _counts(second.stderr) == (N, N - K, K, 0, 0)
    assert "left to other processes" not in second.stderr
    _all_verify(out)
    assert {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in written} == written  # not rewritten
    assert _leftovers(out) == []


# ---- in-process


def _target(tmp_path: Path) -> str:
    path = tmp_path / "d" / "0001.npz"
    path.parent.mkdir(parents=True)
    return str(path)


def test_a_live_claim_and_its_temporaries_are_left_alone(tmp_path: Path) -> None:
    """Two books of this process stand for two processes (flock locks conflict per open file)."""
    path = _target(tmp_path)
    tmp = Path(path).parent / ".0001.npz.abc.tmp"
    mine, other = ClaimBook({"a": 1}), ClaimBook({"a": 1})
    assert mine.take(path) == (None, False)
    tmp.write_bytes(b"being written")
    owner, _ = other.take(path)
    assert owner is not None and owner.pid == os.getpid() and owner.run == mine.me.run
    assert other.sweep([path]) == [] and tmp.exists() and Path(claim_path(path)).exists()
    mine.release(path)
    assert not Path(claim_path(path)).exists()
    other.sweep([path])
    assert not tmp.exists() and _leftovers(tmp_path) == []


def test_a_dead_claim_is_taken_over(tmp_path: Path) -> None:
    path = _target(tmp_path)
    dead = {"pid": 999999, "host": "elsewhere", "since": 1.0, "run": "x"}
    Path(claim_path(path)).write_text(json.dumps(dead))  # no process holds its lock
    tmp = Path(path).parent / ".0001.npz.abc.tmp"
    tmp.write_bytes(b"left by the dead run")
    book = ClaimBook({"a": 1})
    assert book.take(path) == (None, True) and not tmp.exists()
    assert json.loads(Path(claim_path(path)).read_text())["pid"] == os.getpid()
    book.release_all()
    assert _leftovers(tmp_path) == []


def test_a_live_run_with_other_settings_stops_the_later_one(tmp_path: Path) -> None:
    root = tmp_path / "data"
    lst = _adl_data(root)
    out = tmp_path / "out"
    first = out / lst.read_text().splitlines()[1].split()[2].replace(".pfm", ".npz")
    other = ClaimBook({"another": "run"})
    assert other.take(str(first)) == (None, False)
    try:
        with pytest.raises(ValueError, match=rf"other settings: pid {os.getpid()} on .*kill -0 {os.getpid()}"):
            generate_targets(lst, out, None, root=root, target=ADLTarget(ADL_BINS), progress=False, log=lambda m: None)
        assert _outputs(out) == []
    finally:
        other.release_all()


def test_a_claim_of_a_run_with_other_settings_met_later_stops_the_run(tmp_path: Path) -> None:
    path = _target(tmp_path)
    mine, other = ClaimBook({"a": 1}), ClaimBook({"a": 2})
    assert other.take(path) == (None, False)
    with pytest.raises(ValueError, match=rf"other settings: pid {os.getpid()} on .*; wait for it"):
        list(ClaimedSamples(mine, [path], lambda p: False, lambda: None))
    other.release_all()
    assert list(ClaimedSamples(mine, [path], lambda p: False, lambda: None)) == [0]
    mine.release_all()
    assert _leftovers(tmp_path) == []


def test_without_file_locks_claims_are_off(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(fd: int, op: int) -> None:
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(claims_mod.fcntl, "flock", refuse)
    root = tmp_path / "data"
    lst = _adl_data(root)
    logs: list[str] = []
    s = generate_targets(lst, tmp_path / "out", None, root=root, target=ADLTarget(ADL_BINS), progress=False,
                         log=logs.append)
    assert (s.done, s.claimed_elsewhere, s.failed) == (N, 0, [])
    assert any("refuses file locks" in m and "claims are off" in m for m in logs)
    assert _leftovers(tmp_path / "out") == []
