"""pytest-benchmark: MixtureLaplacianCE (forward + backward) against a plain dense implementation.

    python -m pytest benchmarks/bench_loss.py --benchmark-only --benchmark-group-by=param:size

The dense baseline (:func:`dense_mixture_ce`) is the released code's approach: it builds the
(B, K, D, H, W) tensor of per-mode softmaxes, sums it into the dense target and takes the
masked cross-entropy with ``log(p + 1e-30)``; autograd keeps what it needs. The table with
peak memory is ``benchmarks/loss_table.py``. The 256x512 case of the dense baseline needs ~5 GB
and tens of seconds per call on 2 cores: it runs here only with ``MIDAS_BENCH_LARGE=1``.
"""

from __future__ import annotations

import os

import pytest
import torch

from midas_loss.losses import mixture_laplacian_ce

B, K, D = 4, 5, 192
SIZES = {"64x128": (64, 128), "128x256": (128, 256), "256x512": (256, 512)}


def make_inputs(
    b: int = B,
    k: int = K,
    d: int = D,
    h: int = 64,
    w: int = 128,
    *,
    device: str = "cpu",
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Predicted probabilities (leaf, requires grad), MIDAS-like parameters and labels.

    Slot 0 is a label cluster (w in [0.5, 1], mu = label, b in [0.6, 1]); slots 1..K-1 are
    weaker modes anywhere in range with scales in [0.3, 3], the last one empty in a quarter of
    the pixels. The prediction is normalised in place (no large temporaries, so a peak-RSS
    measurement after it sees only the loss's own memory)."""
    g = torch.Generator().manual_seed(seed)
    disp = torch.rand(b, h, w, generator=g) * (d - 2) + 1
    params = torch.empty(b, k, 3, h, w)
    params[:, :, 0] = torch.rand(b, k, h, w, generator=g) * 0.4
    params[:, :, 1] = torch.rand(b, k, h, w, generator=g) * (d - 1)
    params[:, :, 2] = torch.rand(b, k, h, w, generator=g) * 2.7 + 0.3
    params[:, 0, 0] = 0.5 + 0.5 * torch.rand(b, h, w, generator=g)
    params[:, 0, 1] = disp
    params[:, 0, 2] = 0.6 + 0.4 * torch.rand(b, h, w, generator=g)
    params[:, -1, 0] *= torch.rand(b, h, w, generator=g) > 0.25
    pred = torch.rand(b, d, h, w, generator=g).add_(0.05).pow_(4)
    pred.div_(pred.sum(1, keepdim=True))
    return pred.to(device).requires_grad_(), params.to(device), disp.to(device)


def dense_mixture_ce(pred: torch.Tensor, params: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Plain dense MIDAS loss (the release's mode_modeling + ce_loss, paper's valid pixels).

    Builds (B, K, D, H, W); same value as :func:`mixture_laplacian_ce` with ``preset="paper"``
    up to the release's ``log(p + 1e-30)`` (identical for p >> 1e-30)."""
    d = pred.shape[1]
    bins = torch.arange(d, dtype=torch.float32, device=pred.device).view(1, 1, d, 1, 1)
    w, mu, b = params[:, :, 0:1], params[:, :, 1:2], params[:, :, 2:3]
    modes = torch.softmax(-torch.abs(bins - mu) / b.clamp(min=1e-3), dim=2) * w  # (B, K, D, H, W)
    target = modes.sum(1)
    total = target.sum(1, keepdim=True)
    target = target / total.clamp(min=1e-30)
    mask = (disp > 0) & (disp < d) & (total[:, 0] > 0)
    mask = mask.unsqueeze(1).expand_as(target)
    return -(target[mask] * torch.log(pred + 1e-30)[mask]).sum() / (mask.sum() / d)


def ours(pred: torch.Tensor, params: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    return mixture_laplacian_ce(pred, params, disp)


def step(fn, pred, params, disp) -> torch.Tensor:
    """One forward + backward; returns the loss."""
    pred.grad = None
    loss = fn(pred, params, disp)
    loss.backward()
    return loss.detach()


def _sizes(include_large: bool) -> list[str]:
    return [s for s in SIZES if s != "256x512" or include_large]


LARGE = os.environ.get("MIDAS_BENCH_LARGE") == "1"


@pytest.fixture(scope="module", params=_sizes(True))
def size(request):
    return request.param


@pytest.fixture(scope="module")
def inputs(size):
    return make_inputs(h=SIZES[size][0], w=SIZES[size][1])


def test_loss_ours(benchmark, inputs, size):
    benchmark(lambda: step(ours, *inputs))


def test_loss_dense(benchmark, inputs, size):
    if size == "256x512" and not LARGE:
        pytest.skip("dense 256x512 needs ~5 GB and tens of seconds: set MIDAS_BENCH_LARGE=1")
    benchmark.pedantic(
        lambda: step(dense_mixture_ce, *inputs), rounds=1 if size == "256x512" else 3
    )


def test_same_value(inputs, size):
    """Sanity: both compute the same loss and gradient (small size only)."""
    if size != "64x128":
        pytest.skip("checked once")
    pred, params, disp = inputs
    a = step(ours, pred, params, disp)
    ga = pred.grad.clone()
    b = step(dense_mixture_ce, pred, params, disp)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ga, pred.grad, rtol=1e-4, atol=1e-9)
