"""pytest-benchmark: find_modes and cluster_modes against one read pass of the volume.

    python -m pytest benchmarks/bench_target.py --benchmark-only --benchmark-group-by=param:size
"""

from __future__ import annotations

import pytest
import torch
from _volumes import SIZES, ensemble

from midas_loss import cluster_modes, find_modes


def test_read_pass(benchmark, volume, size):
    benchmark(lambda: volume.sum(1))


@pytest.mark.parametrize("max_modes", [8, None])
def test_find_modes(benchmark, volume, size, max_modes):
    benchmark(lambda: find_modes(volume, max_modes=max_modes, check_values=False))


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_cluster_9_members(benchmark, size, backend):
    members, disp = ensemble(9, 1, 192, *SIZES[size])
    modes = torch.cat([find_modes(m, max_modes=8) for m in members], 1)
    del members
    cluster_modes(modes, disp, 192, backend=backend)  # warm-up: numba loads or compiles its kernel
    benchmark(lambda: cluster_modes(modes, disp, 192, backend=backend))
