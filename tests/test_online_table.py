"""benchmarks/online_table.py runs at its tiny size (--quick): both tables, the machine line first."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "online_table.py"


def test_online_table_quick(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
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
    rows = [line[12:29].strip() for line in out if line.startswith("1 x 8 x 16")]
    assert rows == ["cache", "online 2, crop", "online 2"]
    assert next(line for line in out if line.startswith("1 x 8 x 16")).split()[-2] == "1.00x"
    window = {line[:26].strip(): line[26:].split() for line in out if line.startswith(("window", "the crop"))}
    assert list(window) == ["window, margin 0", "window, margin 4", "the crop alone"]
    assert all(0.0 <= float(v[0]) <= 1.0 for v in window.values())
