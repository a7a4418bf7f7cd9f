"""What a GPU would launch for online targets (OnlineTarget): ATen operations counted on the
CPU under ``MIDAS_SCHEDULE=device``, one thread (issue 30). With crops at the borders and in
the middle of the images, each member runs once per step, the target once, and nothing
synchronises with the host; what grows with B is one view per sample and image side (and per
member where the crops sit at different places in their windows), no kernel."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from _members import ConvMember

from midas_loss import MidasTarget, OnlineTarget
from midas_loss.kernels.launches import OpCounter

D = 16
M = 3
#: (y0, x0) of 24 x 40 crops in 48 x 96 images: corners, borders, the middle (window 32 x 64).
CORNERS = [(0, 0), (24, 56), (12, 40), (0, 56), (24, 0), (12, 40), (5, 7), (12, 40)]
pytestmark = pytest.mark.usefixtures("device_schedule")  # tests/conftest.py


def _count(fn: Callable[[], object]) -> tuple[OpCounter, int]:
    """The operations of ``fn`` and its host syncs (``.item()`` under inference mode, which
    reaches the dispatcher as ``item``, included: :data:`~midas_loss.kernels.launches.SYNC_OPS`)."""
    with OpCounter() as ops:
        fn()
    return ops, ops.syncs


def _online(target: MidasTarget, **kw) -> tuple[OnlineTarget, list[int]]:
    members = [ConvMember(i, D).eval() for i in range(M)]
    calls = [0] * M
    for k, m in enumerate(members):
        m.register_forward_pre_hook(lambda *_, k=k: calls.__setitem__(k, calls[k] + 1))
    return OnlineTarget(members, num_bins=D, target=target, margin=4, pad_to=8, **kw), calls


def _batch(b: int, middle: bool) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(b)
    left, right = torch.rand(b, 3, 48, 96, generator=g), torch.rand(b, 3, 48, 96, generator=g)
    disp = 10 * torch.rand(b, 24, 40, generator=g)
    crops = [(12, 40, 24, 40) if middle else (y, x, 24, 40) for y, x in CORNERS[:b]]
    return left, right, disp, crops  # type: ignore[return-value]


@pytest.mark.parametrize("middle", [False, True])
def test_one_member_call_no_sync_and_flat_ops_in_the_batch(middle: bool) -> None:
    online, calls = _online(MidasTarget(backend="torch", max_modes=8, max_clusters=4))
    totals, kernels = {}, {}
    for b in (1, 2, 4, 8):
        left, right, disp, crops = _batch(b, middle)
        online(left, right, disp, crops)  # warm-up
        before = list(calls)
        ops, syncs = _count(lambda left=left, right=right, disp=disp, crops=crops: online(left, right, disp, crops))
        assert [c - p for c, p in zip(calls, before, strict=True)] == [1] * M, b  # one group
        assert syncs == 0, (b, ops.sync_ops)
        totals[b] = ops.total
        kernels[b] = ops.total - ops.by_name["as_strided.default"]
        # the views: each sample's two windows, and (crops at several places) its M volume cuts
        assert ops.by_name["as_strided.default"] == 2 * b + (M if middle else M * b), b
    assert len(set(kernels.values())) == 1, kernels  # nothing else grows with B
    assert totals[8] <= 1.25 * totals[1], totals


def test_what_synchronises_and_what_the_value_check_costs() -> None:
    """The value check (on by default) is a device-side assertion here: 5 operations per
    member, no sync; a target without fixed caps reads its numbers of modes and clusters
    back (once per row chunk each)."""
    left, right, disp, crops = _batch(2, False)
    capped = MidasTarget(backend="torch", max_modes=8, max_clusters=4)
    checked, trusted = _online(capped)[0], _online(capped, check_values=False)[0]
    ops, syncs = _count(lambda: checked(left, right, disp, crops))
    assert syncs == 0 and ops.total - _count(lambda: trusted(left, right, disp, crops))[0].total == 5 * M
    uncapped, _ = _online(MidasTarget(backend="torch"))
    assert _count(lambda: uncapped(left, right, disp, crops))[1] == 2
    per_sample, _ = _online(MidasTarget(backend="torch", max_modes=8, max_clusters=4), target_batch_size=1)
    assert _count(lambda: per_sample(left, right, disp, crops))[1] == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_one_call_per_member_no_sync_and_the_cpu_target(precision: str) -> None:
    """On a GPU: one call per member, no synchronisation (counted there), and the CPU's
    target (within the precision's rounding: bf16 members may move a mode)."""
    target = MidasTarget(backend="torch", max_modes=8, max_clusters=4)
    online, calls = _online(target, precision=precision)
    left, right, disp, crops = _batch(8, False)
    want = online(left, right, disp, crops)
    online.cuda()
    args = (left.cuda(), right.cuda(), disp.cuda(), crops)
    online(*args)
    before = list(calls)
    ops, syncs = _count(lambda: online(*args))
    assert [c - p for c, p in zip(calls, before, strict=True)] == [1] * M and syncs == 0, ops.sync_ops
    got = online(*args).cpu()
    same = (got == want).all(2).float().mean()
    assert got.shape == want.shape and float(same) >= (0.99 if precision == "fp32" else 0.9), float(same)
