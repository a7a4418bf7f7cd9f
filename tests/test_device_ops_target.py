"""What a GPU would launch for the paper target: ATen operations counted on the CPU under
``MIDAS_SCHEDULE=device`` (the accelerator's schedule), one thread.

Budget (issue 22): ``MidasTarget(backend="torch")`` with 9 members uses at most 3,000 ATen
operations at every size from 32x64 to 540x960, and no count grows with H, W, D or the number
of modes beyond the chunks that the memory budgets force.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

from midas_loss import MidasTarget
from midas_loss.kernels import chunks
from midas_loss.kernels.launches import OpCounter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _volumes import ensemble

BUDGET = 3000


pytestmark = pytest.mark.usefixtures("device_schedule")  # tests/conftest.py


def count(members: list[torch.Tensor], disp: torch.Tensor, **kw) -> OpCounter:
    with OpCounter() as ops:
        MidasTarget(backend="torch", **kw)(members, disp)
    return ops


def test_paper_target_within_budget_and_flat_in_size_depth_and_modes() -> None:
    small = count(*ensemble(9, 1, 192, 32, 64))
    assert small.total <= BUDGET, small.top()
    # Larger image, fewer bins, and far more modes per pixel (median ~74 instead of ~10): one
    # chunk each, so the same number of operations.
    assert count(*ensemble(9, 1, 192, 48, 96)).total == small.total
    assert count(*ensemble(9, 1, 48, 32, 64)).total == small.total
    many = ensemble(9, 1, 192, 32, 64, floor=0.2, roughness=0.5)
    assert count(*many).total == small.total
    # A few host syncs: one value check for all members, the mode and cluster counts.
    assert small.syncs <= 6, small.sync_ops


def test_count_grows_only_with_the_chunks_and_fits_at_540x960(monkeypatch: pytest.MonkeyPatch) -> None:
    members, disp = ensemble(9, 1, 192, 32, 64)
    per_row = 9 * 192 * 64
    totals = {}
    for n_chunks in (1, 2, 4):
        monkeypatch.setattr(chunks, "MODES_DEVICE_ELEMENTS", per_row * 32 // n_chunks)
        totals[n_chunks] = count(members, disp).total
    # Linear in the chunks (a chunk that needs fewer slots than the largest is padded: a few
    # operations more or less), nothing else.
    per_chunk = max(totals[2] - totals[1], (totals[4] - totals[2]) / 2)
    assert abs((totals[4] - totals[2]) - 2 * (totals[2] - totals[1])) <= 12, totals
    base = totals[1] - per_chunk
    # 540x960 with the default budget: how many chunks, and the count they give.
    monkeypatch.undo()
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    rows = chunks.rows_per_chunk(9 * 192 * 960, chunks.MODES_DEVICE_ELEMENTS, 540)
    n540 = math.ceil(540 / rows)
    assert n540 == 7
    # Each chunk's clustering fits its own budget at ~21 modes per member (one sub-chunk).
    assert 1 * (9 * 21 + 1) * rows * 960 <= chunks.CLUSTER_DEVICE_POINTS
    assert base + n540 * per_chunk <= BUDGET, (base, per_chunk, n540)


def test_device_schedule_gives_the_cpu_schedules_result(monkeypatch: pytest.MonkeyPatch) -> None:
    members, disp = ensemble(3, 1, 64, 12, 20)
    on_device = MidasTarget(backend="torch")(members, disp)
    monkeypatch.delenv("MIDAS_SCHEDULE")
    assert torch.equal(on_device, MidasTarget(backend="torch")(members, disp))
    assert torch.equal(on_device, MidasTarget(backend="numba")(members, disp))
