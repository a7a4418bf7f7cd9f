"""pytest-benchmark timings of the toy world (run explicitly:
``python -m pytest benchmarks/bench_toy.py --benchmark-only``); the table with thread/process
variants and memory is ``benchmarks/toy_table.py``."""

from __future__ import annotations

import itertools

import pytest
import torch
from _train_step import make_step

from midas_loss.toy import SceneConfig, TinyStereoNet, make_pair

pytest.importorskip("pytest_benchmark")


@pytest.mark.parametrize("occlusion", [True, False])
def test_bench_make_pair_64x128(benchmark, occlusion: bool) -> None:
    pytest.importorskip("skimage")
    cfg = SceneConfig(height=64, width=128, disp_range=(2.0, 44.0))
    make_pair(0, cfg)
    seeds = itertools.count()
    benchmark(lambda: make_pair(next(seeds), cfg, occlusion=occlusion))


@pytest.mark.parametrize("arch", ["gwc", "concat"])
def test_bench_train_step_b8_64x128_d48(benchmark, arch: str) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        net = TinyStereoNet(48, arch=arch, seed=0)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        left, right = torch.rand(8, 3, 64, 128), torch.rand(8, 3, 64, 128)
        target = torch.randint(0, 44, (8, 1, 64, 128))

        step = make_step(net, opt, left, right, target)

        step()
        benchmark.pedantic(step, rounds=5, iterations=1)
    finally:
        torch.set_num_threads(threads)
