"""torchrun sharding of target generation: 2 CPU processes (gloo) against one process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("PIL")
import torch.distributed as dist
from test_generate import REPO, cache_files, make_dataset, one_thread, write_ensemble

from midas_loss.offline.generate import generate_targets

pytestmark = pytest.mark.skipif(
    not dist.is_available() or not dist.is_gloo_available(), reason="needs gloo"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "data"
    lst = make_dataset(root, n=7)  # odd: the shares differ in size
    spec = write_ensemble(root)
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        CUDA_VISIBLE_DEVICES="",
    )
    args = [
        "generate",
        "--list",
        str(lst),
        "--root",
        str(root),
        "--ensemble",
        spec,
        "--workers",
        "0",
        "--no-progress",
    ]
    logs = {n: tmp_path / f"log{n}" for n in (1, 2)}
    for log in logs.values():
        log.mkdir()
    # the one-process run, in-process (no RANK in the environment: it logs to rank0.txt)
    monkeypatch.setenv("MIDAS_TEST_LOG", str(logs[1]))
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    with one_thread():
        s = generate_targets(
            lst, tmp_path / "out1", spec, root=root, progress=False, log=lambda m: None
        )
    assert (s.done, s.world_size) == (7, 1)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={free_port()}",
        "-m",
        "midas_loss",
        *args,
        "--out",
        str(tmp_path / "out2"),
    ]
    r = subprocess.run(
        cmd, env=dict(env, MIDAS_TEST_LOG=str(logs[2])), capture_output=True, text=True, timeout=180
    )
    assert r.returncode == 0, r.stdout + r.stderr
    # rank 0 prints one combined summary
    assert r.stderr.count("images: 7 total, 7 done, 0 skipped, 0 failed") == 1, r.stderr
    assert "on 2 process(es)" in r.stderr
    # shards: disjoint, complete, strided (rank 0 takes samples 0, 2, 4, 6)
    seen = {p.name: p.read_text().split() for p in logs[2].iterdir()}
    assert sorted(seen) == ["rank0.txt", "rank1.txt"]
    shares = [seen["rank0.txt"], seen["rank1.txt"]]
    # every image goes through 2 CoordMembers, so each digest appears twice in its rank's log
    r0, r1 = set(shares[0]), set(shares[1])
    assert len(r0) == 4 and len(r1) == 3 and not (r0 & r1)
    single = (logs[1] / "rank0.txt").read_text().split()
    assert r0 | r1 == set(single) and len(single) == 2 * 7
    assert single[::2][0::2] == shares[0][::2] and single[::2][1::2] == shares[1][::2]
    # results byte-identical
    f1, f2 = cache_files(tmp_path / "out1"), cache_files(tmp_path / "out2")
    assert len(f1) == 7 and [p.relative_to(tmp_path / "out1") for p in f1] == [
        p.relative_to(tmp_path / "out2") for p in f2
    ]
    for a, b in zip(f1, f2, strict=True):
        assert a.read_bytes() == b.read_bytes()
