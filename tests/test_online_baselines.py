"""OnlineTarget with the paper's baselines: ADL (no member runs) and the dense distillation
targets (the online path is how they train at scale)."""

from __future__ import annotations

import pytest
import torch
from test_online import D, members, scene
from torch import nn

from midas_loss import (
    DISTILLATION_METHODS,
    ADLTarget,
    DistillationTarget,
    OnlineTarget,
    adl_target,
    build_target,
    distillation_target,
    loss_for_target,
)
from midas_loss.offline.stages import run_members


class Exploding(nn.Module):
    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        raise AssertionError("ADL must not run the members")


def test_adl_runs_no_member_and_equals_adl_on_the_crop() -> None:
    left, right, disp = scene()
    crop_disp = disp[:, 4:20, 8:40]
    for ens in ([], [Exploding()]):
        online = OnlineTarget(ens, num_bins=D, target=ADLTarget())
        got = online(left, right, crop_disp, crops=[(4, 8, 16, 32)])
        assert torch.equal(got, adl_target(crop_disp, D))  # the release builds it on the crop
    with pytest.raises(ValueError, match="crops\\[0\\]"):
        OnlineTarget([], num_bins=D, target=ADLTarget())(left, right, crop_disp, crops=[(20, 8, 16, 32)])
    with pytest.raises(TypeError, match="members"):
        OnlineTarget([], num_bins=D)  # MIDAS needs members


@pytest.mark.parametrize("method", DISTILLATION_METHODS)
def test_dense_targets_on_full_images_equal_the_members_volumes(method: str) -> None:
    left, right, disp = scene()
    ens = members()
    online = OnlineTarget(ens, num_bins=D, pad_to=8, target=DistillationTarget(method))
    got = online(left, right, disp)
    vols, _ = run_members(ens, left[0], right[0], torch.device("cpu"), 8, None)
    want = distillation_target([v for v in vols], disp, method=method)
    assert got.shape == (1, D, 24, 48)
    assert torch.equal(got, want)


def test_dense_targets_on_crops_in_chunks_and_a_training_step() -> None:
    left, right, disp = scene(h=24, w=64)
    batch_l, batch_r = torch.cat([left, left.flip(-1)]), torch.cat([right, right])
    crops = [(2, 30, 16, 24), (6, 0, 16, 24)]
    label = torch.stack([disp[0, 2:18, 30:54], disp[0, 6:22, 0:24]])
    ens = members(2)
    whole = OnlineTarget(ens, num_bins=D, pad_to=8, target=DistillationTarget("confidence"))(batch_l, batch_r, label, crops)
    one = OnlineTarget(ens, num_bins=D, pad_to=8, target=DistillationTarget("confidence"), target_batch_size=1)(
        batch_l, batch_r, label, crops
    )
    assert whole.shape == (2, D, 16, 24) and torch.equal(whole, one)
    for name in ("adl", *DISTILLATION_METHODS):
        target = build_target(name)  # type: ignore[arg-type]
        online = OnlineTarget(ens, num_bins=D, pad_to=8, target=target)
        student = nn.Conv2d(3, D, 3, padding=1)
        loss = loss_for_target(target, D)(student(batch_l[:, :, 2:18, :24]).log_softmax(1).exp(),
                                          online(batch_l, batch_r, label, crops), label)
        loss.backward()
        assert torch.isfinite(loss) and student.weight.grad.abs().sum() > 0
        assert all(p.grad is None for p in online.parameters())
