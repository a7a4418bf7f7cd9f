"""benchmarks/adl_crop_table.py runs at its small size (--quick): the machine line first, one row
per crop size, and no difference outside the crop's edge columns."""

from __future__ import annotations

import pytest
from _scripts import run_benchmark

pytest.importorskip("skimage")


def test_adl_crop_table_quick(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_benchmark("adl_crop_table.py", ["--quick"], monkeypatch, capsys)
    assert out[0].startswith("machine: ") and "1 thread(s)" in out[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in out if line.startswith("| ") and "x" in line.split("|")[1]]
    assert [r[0] for r in rows] == ["32x64", "16x48"]
    for _crop, differ, edge, outside, max_diff, max_tv, crops in rows:
        assert outside == "0"  # only the edge columns may differ
        assert 0 <= float(differ.rstrip("%")) <= float(edge.rstrip("%")) <= 100
        assert 0 <= float(max_tv) <= 1 and 0 <= float(max_diff) <= 1
        n, of = map(int, crops.split("/"))
        assert of == 3 and 0 <= n <= 3
    # the control: Motorcycle's depth edges meet some crop edge, so the comparison is not trivial
    assert any(float(r[4]) > 0 for r in rows)
