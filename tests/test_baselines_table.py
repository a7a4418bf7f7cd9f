"""benchmarks/baselines_table.py runs at its tiny size (--quick): every row of the family, the machine line first."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "baselines_table.py"


def test_baselines_table_quick(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--quick", "--threads", "1"])
    monkeypatch.setattr(sys, "path", list(sys.path))  # the script puts benchmarks/ first
    import torch

    threads = torch.get_num_threads()
    try:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("machine: ")
    rows = [line.split() for line in out if line.strip().startswith("8x32")]
    names = [" ".join(r[1:-5]) for r in rows]
    assert names == ["midas (numba)", "midas (torch)", "adl (numba)", "adl", "kd", "average", "entropy", "confidence"]
    assert all(float(r[-4]) >= 0 and int(r[-1]) > 0 for r in rows)
