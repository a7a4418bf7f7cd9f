"""The prepared GPU script (benchmarks/device_table.py) runs, here on the CPU at a tiny size, so
that it works the first time a session has a GPU for a few minutes."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "device_table.py"
ROWS = ("read pass", "find_modes K=2", "find_modes all", "cluster_modes", "MidasTarget()", "official",
        "torch, device sched.", "torch, CPU schedule", "numba fused", "loss f+b B=2", "dme")


def test_device_table_on_cpu(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(SCRIPT), "--device", "cpu", "--sizes", "6x10", "--members", "2", "--max-modes", "2",
            "--loss-batch", "2", "--repeat", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the script puts benchmarks/ first
    monkeypatch.setenv("MIDAS_SCHEDULE", "")  # the script sets it (restored after the test)
    runpy.run_path(str(SCRIPT), run_name="__main__")
    lines = [line for line in capsys.readouterr().out.splitlines() if line.lstrip().startswith("6x10")]
    assert [line.split("|")[1].strip() for line in lines] == list(ROWS)
    for line in lines[1:]:  # on the CPU every operation agrees with itself exactly
        assert float(line.split("|")[-1]) == 0.0, line
        ops, syncs = map(int, line.split("|")[-2].split("/"))  # counted under MIDAS_SCHEDULE=device
        assert ops > 0 and syncs >= 0, line
