"""The official preset on the accelerator's schedule (``MIDAS_SCHEDULE=device``): what a GPU
would launch, and the same results as the CPU schedule.

``MidasTarget(preset="official", backend="torch")`` on 9 float32 members at D = 192 must stay
within 3,000 ATen operations (each one or more kernel launches on a GPU) at every size up to
540x960, the count growing only with the row chunks that the device budget
(``chunks.OFFICIAL_DEVICE_ELEMENTS``) forces, and give exactly what the CPU schedule gives
(which tests/test_official_fused.py holds equal to the compiled kernel).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from _backends import needs_numba
from test_official_fused import labels, multimodal

from midas_loss import MidasTarget
from midas_loss.kernels import chunks
from midas_loss.kernels.launches import OpCounter
from midas_loss.official import (
    official_cluster_modes,
    official_find_modes,
    official_target,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _volumes import ensemble

MAX_OPS = 3000
MEMBERS, BINS = 9, 192


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def count(fn, *args, **kwargs) -> tuple[OpCounter, torch.Tensor]:
    with OpCounter() as ops:
        out = fn(*args, **kwargs)
    return ops, out


def official(members, disp) -> torch.Tensor:
    return MidasTarget(preset="official", backend="torch")(members, disp)


def n_chunks(height: int, width: int) -> int:
    per_row = MEMBERS * BINS * width
    return len(list(chunks.chunk_slices(1, height, per_row, chunks.OFFICIAL_DEVICE_ELEMENTS)))


def test_ops_at_32x64_and_same_result(monkeypatch, one_thread):
    members, disp = ensemble(MEMBERS, 1, BINS, 32, 64)
    cpu = official(members, disp)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    ops, dev = count(official, members, disp)
    assert ops.total <= MAX_OPS, ops.top(10)
    assert ops.syncs <= 1, ops.sync_ops  # the value check of the members
    assert torch.equal(dev, cpu)


def test_ops_scale_only_with_chunks(monkeypatch, one_thread):
    # the count does not grow with the image: the same at two sizes in one chunk, and by the
    # same amount per chunk when the budget is patched down to force 2 and 4 chunks
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    totals = {}
    for h, w in ((16, 32), (40, 96)):
        members, disp = ensemble(MEMBERS, 1, BINS, h, w)
        totals[h, w] = count(official, members, disp)[0].total
    assert totals[16, 32] == totals[40, 96] <= MAX_OPS
    members, disp = ensemble(MEMBERS, 1, BINS, 40, 96)
    whole = official(members, disp)
    per_chunk = []
    for parts in (2, 4):
        monkeypatch.setattr(chunks, "OFFICIAL_DEVICE_ELEMENTS", MEMBERS * BINS * 96 * 40 // parts)
        assert n_chunks(40, 96) == parts
        ops, out = count(official, members, disp)
        assert torch.equal(out, whole)  # chunking changes nothing
        per_chunk.append((ops.total - totals[40, 96]) / (parts - 1))
    assert abs(per_chunk[0] - per_chunk[1]) <= 2 and max(per_chunk) < 650  # ~580 per chunk


def test_ops_at_540x960_counted_on_meta_tensors(monkeypatch, one_thread):
    # a meta tensor follows the accelerator's schedule and counts without memory or time;
    # the value check (one sync) cannot run on it, so its cost is measured on CPU at 8x16
    def meta(h, w):
        members = [torch.empty(1, BINS, h, w, device="meta") for _ in range(MEMBERS)]
        return official_target(members, torch.empty(1, h, w, device="meta"), backend="torch",
                               check_values=False)

    members, disp = ensemble(MEMBERS, 1, BINS, 8, 16)
    with monkeypatch.context() as patch:
        patch.setenv("MIDAS_SCHEDULE", "device")
        checked = count(official, members, disp)[0].total
    overhead = checked - count(meta, 8, 16)[0].total
    one = count(meta, 32, 64)[0].total
    assert n_chunks(540, 960) == 4
    ops = count(meta, 540, 960)[0]
    assert ops.syncs == 0
    assert ops.total + overhead <= MAX_OPS
    assert ops.total - 4 * one < 50  # nothing but the chunks grows


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_device_equals_cpu_schedule(monkeypatch, dtype):
    members = multimodal(5, 40, 6, 11, seed=3, dtype=torch.float64).to(dtype)
    disp = labels(1, 6, 11, 40, seed=4, dtype=dtype)
    kws = ({}, {"split_rounds": 7, "cluster_rounds": 4, "min_pts": 3, "radius": 1.5, "eps": 0.01})
    cpu = [official_target(members, disp, backend="torch", **kw) for kw in kws]
    modes = official_find_modes(members[0], rounds=7)
    fused = official_cluster_modes(modes, disp, rounds=6, label_repeats=2)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    for kw, ref in zip(kws, cpu, strict=True):
        assert torch.equal(official_target(members, disp, **kw), ref)  # "auto" gives torch
    monkeypatch.setattr(chunks, "OFFICIAL_DEVICE_ELEMENTS", 5 * 40 * 11)  # one row per chunk
    assert torch.equal(official_target(members, disp), cpu[0])
    assert torch.equal(official_find_modes(members[0], rounds=7), modes)
    assert torch.equal(official_cluster_modes(modes, disp, rounds=6, label_repeats=2), fused)
    mixed = [members[0], members[1].double(), members[2]]  # several dtypes: per-member splits
    monkeypatch.delenv("MIDAS_SCHEDULE")
    ref = official_target(mixed, disp, backend="torch")
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    assert torch.equal(official_target(mixed, disp), ref)


@needs_numba
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_device_equals_compiled_kernel(monkeypatch, dtype):
    g = torch.Generator().manual_seed(5)
    base = torch.randn(1, 2, 96, 5, 9, generator=g, dtype=torch.float64) * 3
    logits = base + torch.randn(MEMBERS, 2, 96, 5, 9, generator=g, dtype=torch.float64) * 0.5
    members = list(logits.softmax(2).to(dtype).unbind(0))
    disp = labels(2, 5, 9, 96, seed=6, dtype=dtype)
    kernel = official_target(members, disp, backend="numba")
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    assert torch.equal(official_target(members, disp), kernel)
    q = torch.randint(0, 4, (3, 1, 23, 3, 5), generator=g).to(dtype) / 1000.0  # ties, eps steps
    qd = labels(1, 3, 5, 23, seed=7, dtype=dtype)
    monkeypatch.delenv("MIDAS_SCHEDULE")
    kernel = official_target(q, qd, backend="numba", radius=1.0)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    assert torch.equal(official_target(q, qd, radius=1.0), kernel)
