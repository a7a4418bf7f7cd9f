"""Running a benchmark script in the test process, as its smoke tests do (one rule for all)."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_benchmark(
    name: str, args: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> list[str]:
    """Run ``benchmarks/<name>`` as ``__main__`` with ``args`` and return its printed lines.

    ``sys.argv`` and ``sys.path`` (the scripts put ``benchmarks/`` first) are restored by
    ``monkeypatch``, torch's thread count in any case.
    """
    script = BENCHMARKS / name
    monkeypatch.setattr(sys, "argv", [str(script), *args])
    monkeypatch.setattr(sys, "path", list(sys.path))
    threads = torch.get_num_threads()
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
    return capsys.readouterr().out.splitlines()
