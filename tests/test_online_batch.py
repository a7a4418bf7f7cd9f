"""OnlineTarget at batch scale: windows of one size (shifted inside the image at its borders),
each member called once per window size, reduced precision, value checks on request."""

from __future__ import annotations

import pytest
import torch
from _members import ConvMember
from test_online import D, ShiftMember, _same_target, members, scene
from torch import nn

from midas_loss import DistillationTarget, MidasTarget, OnlineTarget
from midas_loss.offline.stages import build_target, run_members
from midas_loss.online import crop_window
from midas_loss.online_windows import cut, plan_windows, shifted_window

#: Crops (y0, x0) of 8 x 12 in a 28 x 64 image: every border and corner, and the middle.
CORNERS = [(0, 0), (20, 52), (10, 30), (0, 52), (20, 0), (10, 30), (3, 5), (12, 40)]


def _calls(modules: list[nn.Module]) -> list[int]:
    """A live list of each module's number of forward calls."""
    calls = [0] * len(modules)
    for k, m in enumerate(modules):
        m.register_forward_pre_hook(lambda *_, k=k: calls.__setitem__(k, calls[k] + 1))
    return calls


def _batch(b: int, size: tuple[int, int] = (28, 64), crop: tuple[int, int] = (8, 12)) -> tuple:
    g = torch.Generator().manual_seed(b)
    left, right = torch.rand(b, 3, *size, generator=g), torch.rand(b, 3, *size, generator=g)
    disp = torch.rand(b, *size, generator=g) * (D - 1)
    crops = [(y, x, *crop) for y, x in CORNERS[:b]]
    cd = torch.stack([disp[i, y : y + h, x : x + w] for i, (y, x, h, w) in enumerate(crops)])
    return left, right, disp, cd, crops


def test_shifted_window_keeps_its_size_inside_the_image_and_holds_the_clipped_one() -> None:
    assert shifted_window((10, 100, 20, 30), (200, 300), 64, 8) == crop_window((10, 100, 20, 30), (200, 300), 64, 8)
    assert shifted_window((0, 10, 20, 30), (200, 300), 64, 8) == (0, 0, 36, 110)
    assert shifted_window((180, 270, 20, 30), (200, 300), 64, 8) == (164, 190, 200, 300)
    assert shifted_window((0, 10, 20, 30), (25, 45), 64, 8) == (0, 0, 25, 45)  # an image smaller than the window
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        height, width = (int(v) for v in torch.randint(20, 120, (2,), generator=g))
        h, w = int(torch.randint(1, height + 1, (1,), generator=g)), int(torch.randint(1, width + 1, (1,), generator=g))
        y0, x0 = int(torch.randint(0, height - h + 1, (1,), generator=g)), int(torch.randint(0, width - w + 1, (1,), generator=g))
        top, left, bottom, right = shifted_window((y0, x0, h, w), (height, width), 16, 4)
        ct, cl, cb, cr = crop_window((y0, x0, h, w), (height, width), 16, 4)
        assert (bottom - top, right - left) == (min(height, h + 8), min(width, w + 24))
        assert 0 <= top <= ct and 0 <= left <= cl and cb <= bottom <= height and cr <= right <= width


def test_plan_groups_windows_by_size() -> None:
    sizes = [(28, 64), (28, 64), (10, 30), (28, 64)]
    crops = [(0, 0, 8, 12), (20, 52, 8, 12), (1, 2, 8, 12), (10, 30, 8, 12)]
    shifted = plan_windows(sizes, crops, D, 2)
    assert [g.samples for g in shifted] == [(0, 1, 3), (2,)]
    assert shifted[0].size == (12, 32) and shifted[1].size == (10, 30) and shifted[1].whole
    assert shifted[0].offsets == ((0, 0), (4, 20), (2, 18))
    clipped = plan_windows(sizes, crops, D, 2, "clipped")
    assert [g.samples for g in clipped] == [(0,), (1,), (2,), (3,)]
    x = torch.arange(2 * 5 * 7.0).view(2, 5, 7)
    assert torch.equal(cut(x, (1, 2), (3, 4), 1), x[1, 1:4, 2:6]) and torch.equal(cut(x, (2, 3), (3, 4)), x[:, 2:, 3:])
    with pytest.raises(ValueError, match=r"corner: expected a 3x4 block inside \(5, 7\), got \(3, 0\)"):
        cut(x, (3, 0), (3, 4))


@pytest.mark.parametrize("b", [1, 2, 4, 8])
def test_one_call_per_member_at_borders_and_in_the_middle(b: int) -> None:
    """Every crop of the batch, at a border or not, has a window of one size: each member
    runs once; the target is the one of the members run sample by sample (up to rounding)."""
    left, right, _, cd, crops = _batch(b)
    ens = [ConvMember(i, D).eval() for i in range(3)]
    calls = _calls(ens)
    target = DistillationTarget("average")
    online = OnlineTarget(ens, num_bins=D, pad_to=8, margin=2, target=target)
    got = online(left, right, cd, crops)
    assert calls == [1, 1, 1]
    one_by_one = OnlineTarget(ens, num_bins=D, pad_to=8, margin=2, target=target, batch_members=False)
    want = one_by_one(left, right, cd, crops)
    assert calls == [1 + b] * 3
    assert got.shape == (b, D, 8, 12) and torch.allclose(got, want, rtol=0, atol=1e-6)
    clipped = OnlineTarget(ens, num_bins=D, pad_to=8, margin=2, target=target, windows="clipped")
    clipped(left, right, cd, crops)
    groups = len(plan_windows([(28, 64)] * b, crops, D, 2, "clipped"))
    assert calls == [1 + b + groups] * 3 and (groups > 1) == (b > 1)


def test_shifted_windows_give_the_full_image_target_on_border_crops() -> None:
    """For exactly translation-equivariant members whose receptive field fits in the margin,
    the shifted window gives the full-image target at the borders too (as the clipped one)."""
    left, right, disp = scene(h=28, w=64)
    left, right, disp = torch.cat([left, left.flip(-2)] * 2), torch.cat([right, right.flip(-2)] * 2), torch.cat([disp] * 4)
    target = MidasTarget(backend="torch")
    full = OnlineTarget(members(), num_bins=D, pad_to=1, target=target, batch_members=False)(left, right, disp)
    crops = [(0, 0, 12, 20), (16, 44, 12, 20), (0, 40, 12, 20), (8, 22, 12, 20)]
    cd = torch.stack([disp[i, y : y + h, x : x + w] for i, (y, x, h, w) in enumerate(crops)])
    for rule in ("shifted", "clipped"):
        got = OnlineTarget(members(), num_bins=D, pad_to=1, margin=2, target=target, windows=rule,
                           batch_members=False)(left, right, cd, crops)
        for i, (y, x, h, w) in enumerate(crops):
            want = full[i, :, :, y : y + h, x : x + w]
            if rule == "shifted":  # windows of the full size: bit for bit
                assert _same_target(got[i], want), i
            else:  # narrower windows at the borders: the same up to the float rounding of other sizes
                k = min(got.shape[1], want.shape[0])
                assert torch.allclose(got[i, :k], want[:k], rtol=0, atol=1e-6) and not got[i, k:, 0].any(), i


def test_full_images_equal_generation_bit_for_bit() -> None:
    """On full images the members run on the padded images themselves, as generation runs
    them: one batched call per member (bit for bit here, where the members' forward does not
    depend on the batch size), or one call per image with batch_members=False."""
    left, right, disp = scene()
    left, right, disp = torch.cat([left, left.flip(-1), left.flip(-2)]), torch.cat([right, right.flip(-1), right.flip(-2)]), torch.cat([disp] * 3)
    ens = members()
    calls = _calls(ens)
    for batch in (True, False):
        got = OnlineTarget(ens, num_bins=D, pad_to=8, target=MidasTarget(backend="torch"), batch_members=batch)(
            left, right, disp)
        assert calls == [1 if batch else 1 + 3 + 3] * 3
        for i in range(3):
            vols, _ = run_members(ens, left[i], right[i], torch.device("cpu"), 8, None)
            assert _same_target(got[i], build_target(MidasTarget(backend="torch"), vols, disp[i])), (batch, i)


def test_mixed_sizes_run_once_per_window_size() -> None:
    left, right, _ = scene(h=28, w=64)
    small = (left[0, :, 2:12, 5:35], right[0, :, 2:12, 5:35])  # smaller than the 12 x 32 window
    ens = members(2)
    calls = _calls(ens)
    online = OnlineTarget(ens, num_bins=D, pad_to=4, margin=2, target=MidasTarget(backend="torch"))
    crops = [(0, 0, 8, 12), (1, 3, 8, 12), (20, 52, 8, 12)]
    cd = torch.rand(3, 8, 12) * 10
    got = online([left[0], small[0], left[0].flip(-1)], [right[0], small[1], right[0].flip(-1)], cd, crops)
    assert calls == [2, 2] and got.shape[0] == 3
    for i, (lf, rt) in enumerate([(left[0], right[0]), small, (left[0].flip(-1), right[0].flip(-1))]):
        alone = online(lf[None], rt[None], cd[i : i + 1], crops[i : i + 1])
        assert torch.allclose(got[i, : alone.shape[1]], alone[0], rtol=0, atol=1e-5), i


def test_value_check_on_either_schedule(monkeypatch: pytest.MonkeyPatch) -> None:
    """The members' volumes are checked by default: the detailed check on the CPU's schedule,
    the device-side assertion on the accelerator's (which raises at once on a CPU tensor; its
    cost is counted in tests/test_device_ops_online.py)."""
    class Broken(ShiftMember):
        def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
            out = super().forward(left, right).clone()
            out[:, 0, 0, 0] = float("nan")
            return out

    left, right, disp = scene()
    checked = OnlineTarget([ShiftMember(), Broken()], num_bins=D, pad_to=1, target=MidasTarget(backend="torch"))
    with pytest.raises(ValueError, match=r"members\[1\]: expected finite values, got"):
        checked(left, right, disp)
    monkeypatch.setenv("MIDAS_SCHEDULE", "device")
    with pytest.raises(ValueError, match=r"members\[1\]: expected finite values, got"):
        checked(left, right, disp)  # torch._assert_async fails at once on a CPU tensor, then the detail
    assert checked.check_values and OnlineTarget([ShiftMember()], num_bins=D, pad_to=1)(left, right, disp).shape[0] == 1
    trusted = OnlineTarget([ShiftMember(), Broken()], num_bins=D, pad_to=1, target=MidasTarget(backend="torch"),
                           check_values=False)
    assert trusted(left, right, disp).shape[0] == 1  # not checked


@pytest.mark.parametrize(("precision", "atol"), [("bf16", 1e-2), ("fp16", 2e-3)])
def test_reduced_precision_members_give_a_float32_target_close_to_fp32(precision: str, atol: float) -> None:
    left, right, _, cd, crops = _batch(4)
    ens = [ConvMember(i, D).eval() for i in range(2)]
    target = DistillationTarget("average")  # dense: a smooth function of the volumes
    ref = OnlineTarget(ens, num_bins=D, pad_to=8, margin=2, target=target)(left, right, cd, crops)
    got = OnlineTarget(ens, num_bins=D, pad_to=8, margin=2, target=target, precision=precision)(  # type: ignore[arg-type]
        left, right, cd, crops)
    assert got.dtype == torch.float32 and 0 < float((got - ref).abs().max()) <= atol
    params = OnlineTarget(ens, num_bins=D, pad_to=8, margin=2, precision=precision)(left, right, cd, crops)  # type: ignore[arg-type]
    assert params.dtype == torch.float32 and torch.isfinite(params).all()


def test_refusals_of_the_new_options() -> None:
    with pytest.raises(ValueError, match="windows"):
        OnlineTarget(members(1), num_bins=D, windows="moved")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"compile_options: expected None without compile_members=True"):
        OnlineTarget(members(1), num_bins=D, compile_options={"mode": "default"})
