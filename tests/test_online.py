"""OnlineTarget: targets built in the training step, on full images and on windows around crops."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from midas_loss import MidasTarget, MixtureLaplacianCE, OnlineTarget
from midas_loss.offline.stages import build_target, run_members
from midas_loss.online import crop_window

D = 16


class ShiftMember(nn.Module):
    """Exactly translation-equivariant: per-pixel costs |L(y, x) - R(y, x - d)| (zero outside
    the image), a 3x3 box filter (receptive radius 1), softmax over d."""

    def __init__(self, d: int = D, sharpness: float = 6.0) -> None:
        super().__init__()
        self.d = d
        self.sharpness = nn.Parameter(torch.tensor(sharpness))

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        w = left.shape[-1]
        costs = [(left - F.pad(right, (k, 0))[..., :w]).abs().mean(1) for k in range(self.d)]
        c = F.avg_pool2d(torch.stack(costs, 1), 3, stride=1, padding=1)
        return torch.softmax(-self.sharpness * c, 1)


def scene(h: int = 24, w: int = 48, shift: int = 5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A pair whose left pixel x matches right pixel x - shift (plus noise), and its label."""
    g = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, h, w, generator=g)
    right = torch.roll(left, -shift, -1) + 0.05 * torch.rand(1, 3, h, w, generator=g)
    disp = torch.full((1, h, w), float(shift)) + 0.3 * torch.rand(1, h, w, generator=g)
    return left, right, disp


def members(n: int = 3) -> list[nn.Module]:
    return [ShiftMember(sharpness=4.0 + i) for i in range(n)]


def test_full_image_equals_generation_bit_for_bit() -> None:
    left, right, disp = scene()
    ens = members()
    online = OnlineTarget(ens, num_bins=D, pad_to=8, target=MidasTarget(backend="torch"))
    got = online(left, right, disp)
    vols, d = run_members(ens, left[0], right[0], torch.device("cpu"), 8, None)
    want = build_target(MidasTarget(backend="torch"), vols, disp[0])
    assert d == D
    assert torch.equal(got[0], want)
    assert not got.requires_grad and not got.is_inference()


def _same_target(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal per pixel, whatever the number of (empty) trailing slots."""
    k = max(a.shape[0], b.shape[0])
    pad = lambda t: torch.cat([t, torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(k - t.shape[0], 3, *t.shape[2:])])  # noqa: E731
    return torch.equal(pad(a), pad(b))


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_window_rule_gives_the_full_image_target_on_crops(backend: str) -> None:
    left, right, disp = scene(h=28, w=64)
    left, right, disp = torch.cat([left, left.flip(-2)]), torch.cat([right, right.flip(-2)]), torch.cat([disp, disp])
    target = MidasTarget(backend=backend)
    full = OnlineTarget(members(), num_bins=D, pad_to=1, target=target)(left, right, disp)
    crops = [(6, 30, 12, 20), (3, 40, 12, 20)]
    crop_disp = torch.stack([disp[i, y : y + h, x : x + w] for i, (y, x, h, w) in enumerate(crops)])
    for margin, equal in ((2, True), (0, False)):
        online = OnlineTarget(members(), num_bins=D, pad_to=1, margin=margin, target=target)
        got = online(left, right, crop_disp, crops)
        same = [
            _same_target(got[i], full[i, :, :, y : y + h, x : x + w]) for i, (y, x, h, w) in enumerate(crops)
        ]
        assert all(same) == equal, (margin, same)
    # Without the window (the members on the crop itself) the left columns lose their matches.
    alone = OnlineTarget(members(), num_bins=D, pad_to=1, target=target)(
        torch.stack([left[i, :, y : y + h, x : x + w] for i, (y, x, h, w) in enumerate(crops)]),
        torch.stack([right[i, :, y : y + h, x : x + w] for i, (y, x, h, w) in enumerate(crops)]),
        crop_disp,
    )
    assert not _same_target(alone[0], full[0, :, :, 6:18, 30:50])


def test_crop_window_is_clipped_and_wider_to_the_left() -> None:
    assert crop_window((10, 100, 20, 30), (200, 300), 64, 8) == (2, 28, 38, 138)
    assert crop_window((0, 10, 20, 30), (25, 45), 64, 8) == (0, 0, 25, 45)


def test_training_step_and_members_stay_frozen() -> None:
    left, right, disp = scene()
    ens = members(2)
    online = OnlineTarget(ens, num_bins=D, pad_to=8)
    online.train()
    assert all(not m.training for m in ens) and all(not p.requires_grad for m in ens for p in m.parameters())
    student = ShiftMember(sharpness=1.0)
    logits = torch.log(student(left, right))
    loss = MixtureLaplacianCE(D)(logits, online(left, right, disp), disp)
    loss.backward()
    assert student.sharpness.grad is not None and torch.isfinite(student.sharpness.grad)
    assert all(p.grad is None for m in ens for p in m.parameters())


def test_refusals() -> None:
    left, right, disp = scene()
    with pytest.raises(ValueError, match=r"members: expected D = 24 bins \(the student's\), got 16"):
        OnlineTarget(members(1), num_bins=24, pad_to=1)(left, right, disp)
    with pytest.raises(TypeError, match="members: expected a non-empty sequence of modules, got ShiftMember"):
        OnlineTarget(ShiftMember(), num_bins=D)
    online = OnlineTarget(members(1), num_bins=D, pad_to=1)
    with pytest.raises(ValueError, match=r"crops\[0\]: expected a crop inside the 24x48 image, got \(20, 0, 8, 8\)"):
        online(left, right, disp[:, :8, :8], [(20, 0, 8, 8)])
    with pytest.raises(ValueError, match=r"disp: expected shape \(1, 8, 8\)"):
        online(left, right, disp, [(0, 0, 8, 8)])
    assert np.isfinite(online(left, right, disp[:, :8, :8], [(4, 4, 8, 8)]).numpy()).all()


def test_images_of_different_sizes_as_sequences() -> None:
    """Two sequences of per-sample images (mixed sizes, or windows cut already) give what each
    image gives on its own (members run per sample here: a batched forward may round
    differently), and a batch gives what its samples give as a sequence."""
    left, right, disp = scene(h=28, w=64)
    small = (left[..., 2:22, 5:55], right[..., 2:22, 5:55])
    ens = members(2)
    online = OnlineTarget(ens, num_bins=D, pad_to=4, margin=3, target=MidasTarget(backend="torch"), batch_members=False)
    crops = [(6, 30, 12, 20), (3, 20, 12, 20)]
    cd = torch.stack([disp[0, 6:18, 30:50], disp[0, 5:17, 25:45]])
    got = online([left[0], small[0][0]], [right[0], small[1][0]], cd, crops)
    one = online(left, right, cd[:1], crops[:1])
    two = online(*small, cd[1:], crops[1:])
    assert _same_target(got[0], one[0]) and _same_target(got[1], two[0])
    batch = torch.cat([left, left.flip(-1)]), torch.cat([right, right.flip(-1)])
    assert torch.equal(online(*batch, cd, crops), online(list(batch[0]), list(batch[1]), cd, crops))


def test_sequence_refusals() -> None:
    left, right, disp = scene()
    online = OnlineTarget(members(1), num_bins=D, pad_to=1)
    with pytest.raises(ValueError, match=r"left\[1\], right\[1\]: expected two \(3, H, W\) images of one shape, "
                                         r"got \(3, 24, 48\) and \(3, 24, 40\)"):
        online([left[0], left[0]], [right[0], right[0, :, :, :40]], disp.expand(2, -1, -1))
    with pytest.raises(ValueError, match=r"left, right: expected two sequences of B >= 1 images, got 2 and 1"):
        online([left[0], left[0]], [right[0]], disp.expand(2, -1, -1))
    with pytest.raises(ValueError, match=r"left, right: expected two \(B, 3, H, W\) batches of one shape, "
                                         r"got \(1, 3, 24, 48\) and list"):
        online(left, [right[0]], disp)
    with pytest.raises(ValueError, match=r"crops: expected crops when the images differ in size, got None"):
        online([left[0], left[0, :, :20]], [right[0], right[0, :, :20]], disp.expand(2, -1, -1))


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_target_batch_size_gives_the_same_parameters(backend: str) -> None:
    """Building the target a few samples at a time (to hold fewer volumes) changes nothing but
    the number of empty slots."""
    left, right, disp = scene(h=28, w=64)
    g = torch.Generator().manual_seed(3)
    left = torch.cat([left, left.flip(-2), torch.rand(1, 3, 28, 64, generator=g)])
    right = torch.cat([right, right.flip(-2), torch.rand(1, 3, 28, 64, generator=g)])
    crops = [(6, 30, 12, 20), (3, 40, 12, 20), (10, 20, 12, 20)]
    cd = torch.stack([disp[0, y : y + h, x : x + w] for y, x, h, w in crops])
    target = MidasTarget(backend=backend)
    whole = OnlineTarget(members(), num_bins=D, pad_to=1, margin=2, target=target)(left, right, cd, crops)
    for size in (1, 2):
        part = OnlineTarget(members(), num_bins=D, pad_to=1, margin=2, target=target, target_batch_size=size)(
            left, right, cd, crops)
        assert all(_same_target(part[i], whole[i]) for i in range(3)), size
    with pytest.raises(ValueError, match="target_batch_size"):
        OnlineTarget(members(), num_bins=D, target_batch_size=0)


@pytest.mark.parametrize(("precision", "dtype"), [("fp32", None), ("bf16", torch.bfloat16), ("fp16", torch.float16)])
def test_members_run_under_the_precisions_autocast(precision: str, dtype: torch.dtype | None) -> None:
    seen: list[tuple[bool, torch.dtype]] = []

    class Recording(ShiftMember):
        def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
            seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))
            return super().forward(left, right)

    left, right, disp = scene()
    params = OnlineTarget([Recording()], num_bins=D, pad_to=1, precision=precision)(left, right, disp)  # type: ignore[arg-type]
    assert seen == [(dtype is not None, seen[0][1])] and (dtype is None or seen[0][1] == dtype)
    assert params.dtype == torch.float32 and torch.isfinite(params).all()
