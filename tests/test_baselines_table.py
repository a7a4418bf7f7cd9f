"""benchmarks/baselines_table.py runs at its tiny size (--quick): every row of the family, the machine line first."""

from __future__ import annotations

import pytest
from _scripts import run_benchmark


def test_baselines_table_quick(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_benchmark("baselines_table.py", ["--quick", "--threads", "1"], monkeypatch, capsys)
    assert out[0].startswith("machine: ")
    rows = [line.split() for line in out if line.strip().startswith("8x32")]
    names = [" ".join(r[1:-5]) for r in rows]
    assert names == ["midas (numba)", "midas (torch)", "adl (numba)", "adl", "kd", "average", "entropy", "confidence"]
    assert all(float(r[-4]) >= 0 and int(r[-1]) > 0 for r in rows)
