"""Tests of the tiny cost-volume network (midas_loss.toy.net)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from midas_loss.toy.net import (
    TinyStereoNet,
    _concat_volume,
    _groupwise_correlation,
    _resize_trilinear,
)


def _ref_gwc(left: np.ndarray, right: np.ndarray, nd: int, groups: int) -> np.ndarray:
    b, c, h, w = left.shape
    cpg = c // groups
    out = np.zeros((b, groups, nd, h, w))
    for bi in range(b):
        for g in range(groups):
            ch = slice(g * cpg, (g + 1) * cpg)
            for d in range(nd):
                for y in range(h):
                    for x in range(d, w):
                        out[bi, g, d, y, x] = np.mean(left[bi, ch, y, x] * right[bi, ch, y, x - d])
    return out


def _ref_concat(left: np.ndarray, right: np.ndarray, nd: int) -> np.ndarray:
    b, c, h, w = left.shape
    out = np.zeros((b, 2 * c, nd, h, w))
    for d in range(nd):
        for x in range(d, w):
            out[:, :c, d, :, x] = left[:, :, :, x]
            out[:, c:, d, :, x] = right[:, :, :, x - d]
    return out


def test_cost_volumes_match_reference() -> None:
    g = torch.Generator().manual_seed(0)
    left = torch.randn(2, 6, 3, 7, generator=g, dtype=torch.float64)
    right = torch.randn(2, 6, 3, 7, generator=g, dtype=torch.float64)
    gwc = _groupwise_correlation(left, right, 4, 3)
    np.testing.assert_allclose(gwc.numpy(), _ref_gwc(left.numpy(), right.numpy(), 4, 3), atol=1e-12)
    cat = _concat_volume(left, right, 5)
    np.testing.assert_allclose(cat.numpy(), _ref_concat(left.numpy(), right.numpy(), 5), atol=0)


def test_cost_volume_gradcheck() -> None:
    g = torch.Generator().manual_seed(1)
    left = torch.randn(1, 4, 2, 5, generator=g, dtype=torch.float64, requires_grad=True)
    right = torch.randn(1, 4, 2, 5, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: _groupwise_correlation(a, b, 3, 2), (left, right))
    assert torch.autograd.gradcheck(lambda a, b: _concat_volume(a, b, 3), (left, right))


@pytest.mark.parametrize(
    ("shape", "size", "keep"),
    [
        ((2, 1, 12, 16, 32), (48, 64, 128), None),  # the output layer, x4
        ((1, 1, 13, 63, 93), (52, 252, 372), (50, 250, 370)),  # x4, cropped (odd sizes)
        ((2, 4, 6, 8, 16), (12, 16, 32), None),  # the hourglass, x2
        ((2, 3, 7, 4, 9), (13, 8, 17), None),  # odd sizes, scale not a power of 2
        ((1, 2, 3, 5, 2), (3, 5, 2), None),  # identity
    ],
)
def test_separable_resize_is_trilinear_interpolation(
    shape: tuple[int, ...], size: tuple[int, int, int], keep: tuple[int, int, int] | None
) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*shape, dtype=torch.float64, generator=g, requires_grad=True)
    ref = torch.nn.functional.interpolate(x, size=size, mode="trilinear", align_corners=False)
    if keep is not None:
        ref = ref[..., : keep[0], : keep[1], : keep[2]]
    got = _resize_trilinear(x, size, keep)
    assert got.shape == ref.shape and got.is_contiguous()
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    w = torch.randn(ref.shape, dtype=torch.float64, generator=g)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), x)
    (g_got,) = torch.autograd.grad((got * w).sum(), x)
    torch.testing.assert_close(g_got, g_ref, rtol=0, atol=1e-12)
    f32 = _resize_trilinear(x.detach().float(), size, keep)
    assert f32.dtype == torch.float32
    torch.testing.assert_close(f32, ref.detach().float(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("arch", ["gwc", "concat"])
def test_parameter_count_near_150k(arch: str) -> None:
    net = TinyStereoNet(48, arch=arch)
    n = sum(p.numel() for p in net.parameters())
    assert 120_000 <= n <= 180_000, n
    assert sum(p.numel() for p in TinyStereoNet(48, width=16, arch=arch).parameters()) < n / 2


@pytest.mark.parametrize("arch", ["gwc", "concat"])
@pytest.mark.parametrize(("max_disp", "h", "w"), [(16, 16, 32), (10, 13, 21), (1, 8, 8)])
def test_output_shape_and_normalisation(arch: str, max_disp: int, h: int, w: int) -> None:
    net = TinyStereoNet(max_disp, width=8, groups=4, arch=arch, seed=0)
    x = torch.rand(2, 3, h, w)
    for mode in (True, False):
        net.train(mode)
        with torch.no_grad():
            prob, logits = net(x, torch.rand(2, 3, h, w), return_logits=True)
        assert prob.shape == logits.shape == (2, max_disp, h, w)
        assert (prob >= 0).all()
        torch.testing.assert_close(prob.sum(1), torch.ones(2, h, w), rtol=0, atol=1e-5)
        torch.testing.assert_close(prob, torch.softmax(logits, 1))
        assert isinstance(net(x, x), torch.Tensor)


def test_gradients_reach_every_parameter() -> None:
    net = TinyStereoNet(16, width=8, groups=4, seed=0)
    left, right = torch.rand(2, 3, 16, 24), torch.rand(2, 3, 16, 24)
    target = torch.randint(0, 16, (2, 1, 16, 24))
    _, logits = net(left, right, return_logits=True)
    loss = -torch.log_softmax(logits, 1).gather(1, target).mean()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_input_gradcheck_float64() -> None:
    net = TinyStereoNet(8, width=4, groups=2, blocks=1, seed=0).double().eval()
    g = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, 8, 8, generator=g, dtype=torch.float64, requires_grad=True)
    right = torch.rand(1, 3, 8, 8, generator=g, dtype=torch.float64)
    # a scalar functional of the volume keeps gradcheck cheap (one output)
    weights = torch.rand(1, 8, 8, 8, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: (net(a, right) * weights).sum(), (left,))


def test_seed_determinism_and_global_rng_untouched() -> None:
    state = torch.random.get_rng_state()
    a = TinyStereoNet(16, width=8, seed=3)
    b = TinyStereoNet(16, width=8, seed=3)
    c = TinyStereoNet(16, width=8, seed=4)
    assert torch.equal(torch.random.get_rng_state(), state)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    assert any(
        not torch.equal(va, vc)
        for va, vc in zip(a.state_dict().values(), c.state_dict().values(), strict=True)
    )


def test_architectures_differ_and_share_the_interface() -> None:
    gwc = TinyStereoNet(16, width=8, arch="gwc", seed=0)
    cat = TinyStereoNet(16, width=8, arch="concat", seed=0)
    # the cost volumes differ: 8 correlation groups vs 2 x (width // 4) concatenated channels
    assert gwc.pre[0][0].in_channels == 8
    assert cat.pre[0][0].in_channels == 4
    assert gwc.features.head.out_channels == 8 and cat.features.head.out_channels == 2
    x = torch.rand(1, 3, 16, 16)
    assert gwc.eval()(x, x).shape == cat.eval()(x, x).shape


def test_input_range_imagenet_equals_unit_after_normalisation() -> None:
    unit = TinyStereoNet(16, width=8, seed=0).eval()
    imnet = TinyStereoNet(16, width=8, seed=0, input_range="imagenet").eval()
    assert unit.state_dict().keys() == imnet.state_dict().keys()
    x, y = torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        torch.testing.assert_close(unit(x, y), imnet((x - mean) / std, (y - mean) / std))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float64])
def test_low_and_high_precision(dtype: torch.dtype) -> None:
    net = TinyStereoNet(16, width=8, seed=0).to(dtype).eval()
    x = torch.rand(1, 3, 16, 16, dtype=dtype)
    with torch.no_grad():
        prob = net(x, x)
    assert prob.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 2e-2
    torch.testing.assert_close(
        prob.double().sum(1), torch.ones(1, 16, 16, dtype=torch.float64), rtol=0, atol=tol
    )


def test_learns_a_constant_shift_quickly() -> None:
    """A few Adam steps on one fixed pair lower the cross-entropy clearly (the net can learn)."""
    torch.manual_seed(0)
    net = TinyStereoNet(16, width=8, seed=0)
    img = torch.rand(2, 3, 16, 32)
    right = torch.roll(img, shifts=-5, dims=3)  # x_right = x_left - 5
    target = torch.full((2, 1, 16, 32), 5, dtype=torch.long)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        _, logits = net(img, right, return_logits=True)
        loss = -torch.log_softmax(logits, 1).gather(1, target)[..., 8:].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.7 * losses[0]


def test_validation_messages() -> None:
    with pytest.raises(ValueError, match="max_disp: expected a value >= 1"):
        TinyStereoNet(0)
    with pytest.raises(TypeError, match="max_disp: expected an integer"):
        TinyStereoNet(4.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="groups: expected a divisor of width=32"):
        TinyStereoNet(16, groups=5)
    with pytest.raises(ValueError, match="arch: expected one of 'gwc', 'concat'"):
        TinyStereoNet(16, arch="psm")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="input_range: expected one of"):
        TinyStereoNet(16, input_range="raw")  # type: ignore[arg-type]
    net = TinyStereoNet(8, width=4, groups=2)
    with pytest.raises(ValueError, match=r"left: expected a 4-D tensor \(B, 3, H, W\)"):
        net(torch.rand(3, 8, 8), torch.rand(3, 8, 8))
    with pytest.raises(ValueError, match="left: expected 3 channels"):
        net(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 8))
    with pytest.raises(
        ValueError, match=r"right: expected the shape of left, \(1, 3, 8, 8\), got \(1, 3, 8, 9\)"
    ):
        net(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 9))
    with pytest.raises(TypeError, match="right: expected the dtype of left"):
        net(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8, dtype=torch.float64))
    with pytest.raises(TypeError, match="left: expected a floating-point tensor"):
        net(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), torch.zeros(1, 3, 8, 8, dtype=torch.uint8))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_forward_matches_cpu() -> None:
    net = TinyStereoNet(16, width=8, seed=0).eval()
    x, y = torch.rand(1, 3, 16, 24), torch.rand(1, 3, 16, 24)
    with torch.no_grad():
        cpu = net(x, y)
        gpu = net.cuda()(x.cuda(), y.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-4)
