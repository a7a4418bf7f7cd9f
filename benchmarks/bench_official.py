"""pytest-benchmark: the official preset's mode split and clustering (midas_loss.official).

    python -m pytest benchmarks/bench_official.py --benchmark-only --benchmark-group-by=param:size

Set ``MIDAS_RELEASE`` to a checkout of xxxupeng/MIDAS to time the release's own
``mode_split`` / ``mode_clustering`` on the same inputs (CPU).
"""

from __future__ import annotations

import os

import pytest
import torch
from _volumes import SIZES, ensemble
from official_table import release_functions

from midas_loss.official import official_cluster_modes, official_find_modes


def test_read_pass(benchmark, volume, size):
    benchmark(lambda: volume.sum(1))


def test_official_find_modes(benchmark, volume, size):
    benchmark(lambda: official_find_modes(volume, check_values=False))


def test_release_mode_split(benchmark, volume, size):
    rel = release_functions(os.environ.get("MIDAS_RELEASE"))
    if rel is None:
        pytest.skip("set MIDAS_RELEASE to time the release")
    benchmark.pedantic(lambda: rel["mode_split"](volume.clone()), rounds=2, iterations=1)


def test_official_cluster_9_members(benchmark, size):
    members, disp = ensemble(9, 1, 192, *SIZES[size])
    modes = torch.cat([official_find_modes(m, check_values=False) for m in members], 1)
    benchmark(lambda: official_cluster_modes(modes, disp, check_values=False))
