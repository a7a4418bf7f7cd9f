"""benchmarks/online_table.py runs at its tiny size (--quick): the three tables, the machine line first."""

from __future__ import annotations

import pytest
from _scripts import run_benchmark


def test_online_table_quick(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_benchmark("online_table.py", ["--quick", "--threads", "1"], monkeypatch, capsys)
    assert out[0].startswith("machine: ")
    rows = {(int(line[:2]), line[3:23].strip()): line[23:].split() for line in out if line[:2] in (" 1", " 2")}
    assert list(rows) == [(b, t) for b in (1, 2) for t in ("cache", "online, per sample", "online")]
    assert all(rows[b, "cache"][0] == "-" for b in (1, 2))  # nothing counted for the cache
    calls = {key: int(v[0]) for key, v in rows.items() if key[1] != "cache"}
    assert calls == {(1, "online, per sample"): 2, (1, "online"): 2, (2, "online, per sample"): 4, (2, "online"): 2}
    assert all(int(v[2]) == 0 for key, v in rows.items() if key[1] != "cache")  # no host sync
    assert rows[1, "cache"][-2] == "1.00x"
    window = {line[:26].strip(): line[26:].split() for line in out if line.startswith(("window", "the crop"))}
    assert list(window) == ["window, margin 0", "window, margin 4", "the crop alone"]
    assert all(0.0 <= float(v[0]) <= 1.0 for v in window.values())
    border = [line.split() for line in out if line[:6].strip() in ("0", "4") and "/" in line]
    assert [r[0] for r in border] == ["0", "4"] and all(r[1].endswith("/2") for r in border)
    assert any(line.startswith("batched against one-by-one member calls") for line in out)
