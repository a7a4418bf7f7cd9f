"""What a GPU would launch for online targets (OnlineTarget): ATen operations counted on the
CPU under ``MIDAS_SCHEDULE=device``, one thread. Beyond the members' own forwards (one per
member and sample), the windows and crops cost a handful of operations per forward, and the
target is built once per batch: its count does not grow with B."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import nn

from midas_loss import MidasTarget, OnlineTarget
from midas_loss.kernels.launches import OpCounter

D = 16
pytestmark = pytest.mark.usefixtures("device_schedule")  # tests/conftest.py


class Member(nn.Module):
    """A fixed random 3x3 convolution of both images, softmax over D bins."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.conv = nn.Conv2d(6, D, 3, padding=1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return (self.conv(torch.cat((left, right), 1)) * 3.0).softmax(1)


def _count(fn: Callable[[], object]) -> OpCounter:
    with OpCounter() as ops:
        fn()
    return ops


def test_ops_are_the_members_forwards_plus_one_target_per_batch() -> None:
    members = [Member(i).eval() for i in range(3)]
    online = OnlineTarget(members, num_bins=D, target=MidasTarget(backend="torch"), margin=4, pad_to=8)
    g = torch.Generator().manual_seed(0)
    totals, syncs = {}, {}
    with torch.inference_mode():
        forward = _count(lambda: members[0](torch.rand(1, 3, 40, 56), torch.rand(1, 3, 40, 56))).total
    for b in (1, 2, 4):
        left, right = torch.rand(b, 3, 48, 96, generator=g), torch.rand(b, 3, 48, 96, generator=g)
        disp = 10 * torch.rand(b, 24, 40, generator=g)
        crops = [(12, 40, 24, 40)] * b  # windows of 32 x 60, padded to 40 x 64
        online(left, right, disp, crops)  # warm-up
        ops = _count(lambda left=left, right=right, disp=disp, crops=crops: online(left, right, disp, crops))
        totals[b], syncs[b] = ops.total, ops.syncs
    per_sample = (totals[4] - totals[2]) / 2
    assert totals[2] - totals[1] == per_sample, totals  # linear in B
    # per sample: M member forwards and at most 8 operations each for the window, pad and crop
    assert 3 * forward <= per_sample <= 3 * (forward + 8), (per_sample, forward)
    target = totals[1] - per_sample  # what does not grow with B: the target, built once
    assert 0 < target <= 600, totals
    assert set(syncs.values()) == {1}  # the members' volumes checked once per batch
