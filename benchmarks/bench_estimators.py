"""pytest-benchmark timings of the disparity estimators (run explicitly:
``python -m pytest benchmarks/bench_estimators.py --benchmark-only``); the table with time and
peak memory of DME against a straightforward implementation is
``benchmarks/estimators_table.py``.

``straightforward_dme`` below is the comparison point: the same rule written the obvious way,
as the ADL release does it: the blur as a grouped ``conv1d`` over a (1, B*H*W, D) copy, the
boundary searches over ``(D+1)``-wide int64 index volumes repeated over every pixel, with
sentinel bins concatenated at both ends, and float masks. It is checked against
:func:`midas_loss.estimators.dme` here before being timed.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from midas_loss.estimators import argmax_disparity, dme, soft_argmin

pytest.importorskip("pytest_benchmark")


def straightforward_dme(prob: Tensor) -> Tensor:
    """The DME rule with (D+1)-wide index volumes (float32), output (B, H, W)."""
    b, d, h, w = prob.shape
    x = prob.float()
    seq = x.permute(0, 2, 3, 1).reshape(1, b * h * w, d)
    kernel = torch.full((b * h * w, 1, 5), 0.2, dtype=x.dtype, device=x.device)
    blur = F.conv1d(seq, kernel, padding=2, groups=b * h * w)
    blur = blur.reshape(b, h, w, d).permute(0, 3, 1, 2)

    def window(curve: Tensor) -> Tensor:
        a = curve.argmax(1, keepdim=True)
        idx = torch.arange(d + 1, device=x.device).view(1, d + 1, 1, 1).repeat(b, 1, h, w)
        inf = torch.full((b, 1, h, w), float("inf"), dtype=x.dtype, device=x.device)
        padded = torch.cat((inf, curve, inf), 1)  # bins -1 .. D
        rise = padded[:, 1:] > padded[:, :-1]  # j = 0..D: c_j > c_{j-1}
        right = torch.where(rise & (idx > a), idx, d + 1).amin(1, keepdim=True) - 1
        fall = padded[:, 1:-1] < padded[:, :-2]  # j = 0..D-1: c_j < c_{j-1}
        left = torch.where(fall & (idx[:, :d] <= a), idx[:, :d], -1).amax(1, keepdim=True)
        half = torch.minimum(right - a, a - left)
        lopsided = (2 * a - left - right).abs() >= 3
        lo = torch.where(lopsided, a - half, left)
        hi = torch.where(lopsided, a + half, right)
        return ((idx[:, :d] >= lo) & (idx[:, :d] <= hi)).float()

    first = window(blur)
    second = window(blur * (1 - first)) * (1 - first)
    y, z = x * first, x * second
    kept = torch.where(y.sum(1, keepdim=True) >= z.sum(1, keepdim=True), y, z)
    mass = kept.sum(1)
    bins = torch.arange(d, dtype=x.dtype, device=x.device).view(1, d, 1, 1)
    mean = (kept * bins).sum(1) / mass.clamp_min(torch.finfo(x.dtype).tiny)
    return mean.to(prob.dtype)


def multimodal_volume(b: int, d: int, h: int, w: int, *, seed: int = 0) -> Tensor:
    """Softmax-like volumes with three Laplacian modes of random weight and width, float32."""
    g = torch.Generator().manual_seed(seed)
    bins = torch.arange(d, dtype=torch.float32).view(1, 1, d, 1, 1)
    mu = torch.rand(b, 3, 1, h, w, generator=g) * (d - 1)
    scale = torch.rand(b, 3, 1, h, w, generator=g) * 3 + 0.5
    weight = torch.rand(b, 3, 1, h, w, generator=g)
    p = (weight * torch.exp(-(bins - mu).abs() / scale)).sum(1) + 1e-4
    return p / p.sum(1, keepdim=True)


def test_straightforward_matches_dme() -> None:
    x = multimodal_volume(2, 48, 8, 8)
    torch.testing.assert_close(straightforward_dme(x), dme(x), rtol=0, atol=1e-4)


SHAPES = {"1x192x64x128": (1, 192, 64, 128), "1x192x256x512": (1, 192, 256, 512)}


@pytest.fixture(params=list(SHAPES), scope="module")
def volume(request) -> Tensor:
    return multimodal_volume(*SHAPES[request.param])


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_bench_dme(benchmark, volume: Tensor) -> None:
    benchmark.pedantic(lambda: dme(volume, check_values=False), rounds=3, warmup_rounds=1)


def test_bench_straightforward_dme(benchmark, volume: Tensor) -> None:
    benchmark.pedantic(lambda: straightforward_dme(volume), rounds=3, warmup_rounds=1)


def test_bench_soft_argmin(benchmark, volume: Tensor) -> None:
    benchmark.pedantic(lambda: soft_argmin(volume, check_values=False), rounds=3, warmup_rounds=1)


def test_bench_argmax(benchmark, volume: Tensor) -> None:
    benchmark.pedantic(
        lambda: argmax_disparity(volume, check_values=False), rounds=3, warmup_rounds=1
    )
