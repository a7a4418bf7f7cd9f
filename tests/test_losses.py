"""MixtureLaplacianCE and LaplacianCE against a plain dense float64 cross-entropy."""

from __future__ import annotations

import pytest
import torch
from _dispatch import RecordSizes

from midas_loss import official_label_correction
from midas_loss.losses import (
    GWCNET_WEIGHTS,
    PCWNET_WEIGHTS,
    PSMNET_WEIGHTS,
    LaplacianCE,
    MixtureLaplacianCE,
    laplacian_ce,
    mixture_laplacian_ce,
)
from midas_loss.mixture import MIN_SCALE

CUDA = torch.cuda.is_available()


# ---------------------------------------------------------------------------------------------
# plain references (dense, float64, written out)


def dense_target(params: torch.Tensor, d: int) -> torch.Tensor:
    """sum_k w_k softmax_d(-|d - mu_k| / b_k) / sum_k w_k over slots with w > 0 (float64)."""
    p = params.double()
    w, mu, b = p[:, :, 0:1], p[:, :, 1:2], p[:, :, 2:3]
    active = (w > 0) & torch.isfinite(w) & torch.isfinite(mu) & torch.isfinite(b)
    w = torch.where(active, w, 0.0)
    mu = torch.where(active, mu, 0.0)
    b = torch.where(active, b, 1.0).clamp_min(MIN_SCALE)
    bins = torch.arange(d, dtype=torch.float64).view(1, 1, d, 1, 1)
    mix = (torch.softmax(-(bins - mu).abs() / b, dim=2) * w).sum(1)
    total = mix.sum(1, keepdim=True)
    return torch.where(total > 0, mix / total.clamp_min(1e-300), 0.0)


def reference_ce(pred, target, disp=None, valid_mask=None, *, from_logits=False, reduction="mean"):
    """-sum_d t log p per pixel, over pixels with finite 0 < disp < D, weight and mask."""
    d = pred.shape[1]
    t = dense_target(target, d) if target.dim() == 5 else target
    logp = torch.log_softmax(pred, 1) if from_logits else torch.log(pred)
    per_pixel = -(t * logp).sum(1)
    valid = t.sum(1) > 0
    if disp is not None:
        valid = valid & torch.isfinite(disp) & (disp > 0) & (disp < d)
    if valid_mask is not None:
        valid = valid & valid_mask
    per_pixel = torch.where(valid, per_pixel, 0.0)
    if reduction == "none":
        return per_pixel
    if reduction == "sum":
        return per_pixel.sum()
    return per_pixel.sum() / valid.sum().clamp_min(1)


def release_target_and_mask(params, disp, d):
    """The release's train.py: mode_correction, mode_modeling, and its mask (D - 1 for 191)."""
    m = params.clone().double()
    others = m[:, 1:, 0].sum(1)
    keep = m[:, 0, 0] > others
    m[:, 0, 0] = m[:, 0, 0] * keep + others * ~keep
    m[:, 0, 1] = disp
    m[:, 0, 2] = (m[:, 0, 2] - m[:, 0, 2].mean() + 0.8).clamp(min=0.6, max=1.0)
    bins = torch.arange(d, dtype=torch.float64)[None, None, :, None, None]
    res = (
        torch.softmax(-torch.abs(bins - m[:, :, 1:2]) / m[:, :, 2:3].clamp(min=1e-3), dim=2)
        * m[:, :, 0:1]
    ).sum(1)
    t = res / res.sum(1, keepdim=True).clamp(min=1e-3, max=1e3)
    mask = (
        (disp > 0)
        & (disp <= d - 1)
        & torch.isclose(t.sum(1), torch.tensor(1.0, dtype=torch.float64), atol=1e-3)
    )
    return t, mask


def make_case(b=2, k=3, d=24, h=5, w=4, *, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    params = torch.empty(b, k, 3, h, w, dtype=torch.float64)
    params[:, :, 0] = torch.rand(b, k, h, w, generator=g, dtype=torch.float64)
    params[:, :, 1] = torch.rand(b, k, h, w, generator=g, dtype=torch.float64) * (d + 2) - 1
    params[:, :, 2] = torch.rand(b, k, h, w, generator=g, dtype=torch.float64) * 3 + 0.2
    params[:, -1, 0] *= torch.rand(b, h, w, generator=g, dtype=torch.float64) > 0.5  # empty slots
    params[0, :, 0, 0, 1] = 0  # a pixel without weight
    disp = torch.rand(b, h, w, generator=g, dtype=torch.float64) * d
    disp[0, 0, 0] = float("nan")
    disp[0, 1, 0] = 0.0  # invalid: bound is strict
    disp[0, 1, 1] = float(d)  # invalid
    disp[1, 0, 0] = d - 0.5  # valid for the paper preset, not for the official one
    disp[1, 0, 1] = float("inf")
    logits = torch.randn(b, d, h, w, generator=g, dtype=torch.float64) * 2
    prob = torch.softmax(logits, 1)
    return prob.to(dtype), logits.to(dtype), params.to(dtype), disp.to(dtype)


# ---------------------------------------------------------------------------------------------
# values


@pytest.mark.parametrize("from_logits", [False, True])
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_matches_dense_reference(from_logits, reduction):
    prob, logits, params, disp = make_case()
    x = logits if from_logits else prob
    mask = torch.rand(disp.shape, generator=torch.Generator().manual_seed(5)) > 0.2
    for dm in ((None, None), (disp, None), (disp, mask), (None, mask)):
        got = mixture_laplacian_ce(x, params, *dm, from_logits=from_logits, reduction=reduction)
        ref = reference_ce(x, params, *dm, from_logits=from_logits, reduction=reduction)
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)


def test_valid_pixel_rule_paper():
    prob, _, params, disp = make_case()
    per = mixture_laplacian_ce(prob, params, disp, reduction="none")
    assert per.shape == disp.shape
    for b, y, x in [(0, 0, 0), (0, 1, 0), (0, 1, 1), (1, 0, 1), (0, 0, 1)]:
        assert per[b, y, x] == 0  # NaN, 0, D, inf label; no weight
    assert per[1, 0, 0] > 0  # disp = D - 0.5 is inside (0, D)


def test_float32_and_chunking():
    prob, logits, params, disp = make_case(h=9, w=7, d=40)
    ref = reference_ce(prob, params, disp)
    for chunk in (1, 2 * 40 * 7 * 3, None):
        got = mixture_laplacian_ce(prob.float(), params.float(), disp.float(), chunk_elements=chunk)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), ref, rtol=1e-5, atol=1e-5)
    got = mixture_laplacian_ce(
        logits.float(), params.float(), disp.float(), from_logits=True, chunk_elements=50
    )
    torch.testing.assert_close(
        got.double(), reference_ce(logits, params, disp, from_logits=True), rtol=1e-5, atol=1e-5
    )


def test_dense_target_is_accepted():
    prob, logits, params, disp = make_case()
    t = dense_target(params, prob.shape[1])
    torch.testing.assert_close(
        mixture_laplacian_ce(prob, t, disp), mixture_laplacian_ce(prob, params, disp)
    )
    torch.testing.assert_close(
        mixture_laplacian_ce(logits, t, disp, from_logits=True),
        mixture_laplacian_ce(logits, params, disp, from_logits=True),
    )


def test_deep_supervision_weights():
    prob, _, params, disp = make_case()
    outs = [
        prob,
        torch.softmax(torch.randn_like(prob), 1),
        torch.softmax(2 * torch.randn_like(prob), 1),
    ]
    got = mixture_laplacian_ce(outs, params, disp, weights=PSMNET_WEIGHTS)
    ref = sum(
        wt * reference_ce(o, params, disp) for wt, o in zip(PSMNET_WEIGHTS, outs, strict=True)
    )
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    # None: every output weighs 1; reduction "none" is the weighted per-pixel sum.
    torch.testing.assert_close(
        mixture_laplacian_ce(outs, params, disp), sum(reference_ce(o, params, disp) for o in outs)
    )
    per = mixture_laplacian_ce(outs, params, disp, weights=(0.5, 0.7, 1.0), reduction="none")
    ref = sum(
        wt * reference_ce(o, params, disp, reduction="none")
        for wt, o in zip(PSMNET_WEIGHTS, outs, strict=True)
    )
    torch.testing.assert_close(per, ref, rtol=1e-12, atol=1e-12)
    assert GWCNET_WEIGHTS == (0.5, 0.5, 0.7, 1.0) and PCWNET_WEIGHTS == (0.5, 0.5, 0.5, 0.7, 1.0)
    assert PSMNET_WEIGHTS == (0.5, 0.7, 1.0)
    # A tuple works as well as a list, and a single tensor takes a one-entry weight list.
    torch.testing.assert_close(
        mixture_laplacian_ce(tuple(outs), params, disp, weights=PSMNET_WEIGHTS), got
    )
    torch.testing.assert_close(
        mixture_laplacian_ce(prob, params, disp, weights=[2.0]),
        2 * reference_ce(prob, params, disp),
    )


def test_weights_length_mismatch_is_an_error():
    prob, _, params, disp = make_case()
    with pytest.raises(
        ValueError, match=r"weights: expected 3 entries \(one per prediction in pred\), got 4"
    ):
        mixture_laplacian_ce([prob] * 3, params, disp, weights=GWCNET_WEIGHTS)
    with pytest.raises(
        ValueError, match=r"weights: expected 1 entries \(one per prediction in pred\), got 3"
    ):
        mixture_laplacian_ce(prob, params, disp, weights=PSMNET_WEIGHTS)
    with pytest.raises(ValueError, match=r"weights: expected 5 entries"):
        MixtureLaplacianCE(24, weights=PSMNET_WEIGHTS)([prob] * 5, params, disp)
    with pytest.raises(TypeError, match=r"weights: expected a sequence of numbers"):
        mixture_laplacian_ce(prob, params, disp, weights=1.0)


# ---------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("from_logits", [False, True])
def test_gradcheck(from_logits):
    prob, logits, params, disp = make_case(b=2, k=3, d=9, h=3, w=4)
    x = (logits if from_logits else prob).clone().requires_grad_()
    mask = torch.ones_like(disp, dtype=torch.bool)
    mask[1, 2, 3] = False

    def f(x):
        return mixture_laplacian_ce(
            x, params, disp, mask, from_logits=from_logits, chunk_elements=2 * 9 * 4
        )

    assert torch.autograd.gradcheck(f, (x,))

    def f2(x, y):  # deep supervision, per-pixel output
        return mixture_laplacian_ce(
            [x, y],
            params,
            disp,
            from_logits=from_logits,
            weights=(0.3, 1.1),
            reduction="none",
            chunk_elements=50,
        )

    y = (
        torch.randn_like(logits) if from_logits else torch.softmax(torch.randn_like(logits), 1)
    ).requires_grad_()
    assert torch.autograd.gradcheck(f2, (x, y), fast_mode=True)

    t = dense_target(params, 9)
    t = torch.where(
        t.sum(1, keepdim=True) > 0, t, 1.0 / 9
    ).requires_grad_()  # validity is not smooth at t = 0

    def f3(x, t):  # a dense target that requires grad gets one too
        return mixture_laplacian_ce(
            x, t, disp, from_logits=from_logits, reduction="sum", chunk_elements=40
        )

    assert torch.autograd.gradcheck(f3, (x, t), fast_mode=True)


@pytest.mark.parametrize("from_logits", [False, True])
def test_gradients_match_autograd_through_the_dense_reference(from_logits):
    prob, logits, params, disp = make_case(d=30, h=6, w=5, seed=3)
    x = (logits if from_logits else prob).clone().requires_grad_()
    (g,) = torch.autograd.grad(mixture_laplacian_ce(x, params, disp, from_logits=from_logits), x)
    (r,) = torch.autograd.grad(reference_ce(x, params, disp, from_logits=from_logits), x)
    torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-14)
    # float32 against the float64 reference
    x32 = x.detach().float().requires_grad_()
    (g32,) = torch.autograd.grad(
        mixture_laplacian_ce(x32, params.float(), disp.float(), from_logits=from_logits), x32
    )
    torch.testing.assert_close(g32.double(), r, rtol=1e-4, atol=1e-6)


def test_saved_memory_is_per_pixel_parameters_only():
    """Apart from the prediction itself, nothing of size (B, D, H, W) is kept for backward."""
    b, k, d, h, w = 2, 5, 64, 8, 6
    prob, _, params, disp = make_case(b=b, k=k, d=d, h=h, w=w, dtype=torch.float32)
    x = prob.requires_grad_()
    saved = []

    def pack(t):
        saved.append(t)
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = mixture_laplacian_ce(x, params, disp)
    others = [t for t in saved if t.data_ptr() != x.data_ptr()]
    assert others, "expected the coefficients among the saved tensors"
    assert max(t.numel() for t in others) <= b * k * h * w
    loss.backward()
    assert torch.isfinite(x.grad).all()


def test_no_bkdhw_tensor_in_forward_or_backward():
    b, k, d, h, w = 2, 5, 64, 8, 6
    prob, logits, params, disp = make_case(b=b, k=k, d=d, h=h, w=w, dtype=torch.float32)
    chunk = b * k * d * w * 2
    for from_logits, x0 in ((False, prob), (True, logits)):
        x = x0.clone().requires_grad_()
        with RecordSizes() as rec:
            loss = mixture_laplacian_ce(
                x, params, disp, from_logits=from_logits, chunk_elements=chunk
            )
            loss.backward()
        assert max(rec.sizes) <= max(chunk, b * d * h * w) < b * k * d * h * w


# ---------------------------------------------------------------------------------------------
# numerics


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_half_precision_and_exact_zeros_are_finite(dtype):
    prob, logits, params, disp = make_case(d=48, h=6, w=6, seed=1, dtype=torch.float32)
    sharp = torch.softmax(logits * 20, 1)  # underflows to exact zeros in half precision
    sharp[:, :5] = 0  # and exact zeros anyway
    x = sharp.to(dtype).requires_grad_()
    loss = mixture_laplacian_ce(x, params.to(dtype), disp.to(dtype))
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert x.grad.dtype == dtype and bool(torch.isfinite(x.grad).all())
    z = (logits * 40).to(dtype).requires_grad_()
    loss = mixture_laplacian_ce([z, z], params, disp, from_logits=True, weights=(0.5, 1.0))
    assert torch.isfinite(loss)
    loss.backward()
    assert bool(torch.isfinite(z.grad).all())
    # The same value as the float64 reference on the same (rounded) probabilities, clamped at
    # the dtype's smallest normal number (fp16: 6.1e-5, so that 1/p stays finite in fp16).
    xp = prob.to(dtype)
    floor = torch.finfo(dtype).tiny
    torch.testing.assert_close(
        mixture_laplacian_ce(xp, params, disp).double(),
        reference_ce(xp.double().clamp_min(floor), params.double(), disp.double()),
        rtol=1e-5,
        atol=1e-5,
    )


def test_all_invalid_batch_is_a_connected_zero():
    prob, logits, params, disp = make_case(dtype=torch.float32)
    for from_logits, x0 in ((False, prob), (True, logits)):
        x = x0.clone().requires_grad_()
        for kw in (
            {"valid_mask": torch.zeros_like(disp, dtype=torch.bool)},
            {"disp": torch.full_like(disp, float("nan"))},
        ):
            loss = mixture_laplacian_ce(x, params, from_logits=from_logits, **kw)
            assert loss.item() == 0.0 and loss.requires_grad and loss.grad_fn is not None
            (g,) = torch.autograd.grad(loss, x)
            assert bool((g == 0).all())
    empty = torch.zeros_like(params)
    x = prob.clone().requires_grad_()
    loss = mixture_laplacian_ce(x, empty, disp, reduction="sum")
    loss.backward()
    assert loss.item() == 0.0 and bool((x.grad == 0).all())


def test_nan_label_and_nan_placeholders():
    prob, _, params, disp = make_case(dtype=torch.float32)
    p = params.clone()
    p[:, -1, 1] = torch.where(p[:, -1, 0] > 0, p[:, -1, 1], float("nan"))  # NaN in empty slots
    disp = disp.clone()
    disp[1, 2, 2] = float("nan")
    x = prob.clone().requires_grad_()
    per = mixture_laplacian_ce(x, p, disp, reduction="none")
    assert bool(torch.isfinite(per).all()) and per[1, 2, 2] == 0
    per.sum().backward()
    assert bool(torch.isfinite(x.grad).all()) and bool((x.grad[1, :, 2, 2] == 0).all())


# ---------------------------------------------------------------------------------------------
# official preset


def test_official_preset_reproduces_the_release():
    prob, logits, params, disp = make_case(d=32, h=6, w=7, seed=4)
    params = params.clone()
    params[0, :, 0, 2, 2] = 1e-4  # total weight below the release's 1e-3 clamp: dropped
    params[1, 0, 0, 3, 3] = 5e3  # above 1e3: dropped
    params[1, :, 0, 4, 4] = torch.tensor([9.995e-4, 0.0, 0.0], dtype=torch.float64)  # kept by atol
    params[0, :, 0, 4, 4] = torch.tensor([9.985e-4, 0.0, 0.0], dtype=torch.float64)  # just outside
    disp = disp.clone()
    disp[0, 5, 5] = 31.0  # D - 1: kept by the release
    disp[1, 0, 0] = 31.5  # inside (0, D) but above D - 1: dropped by the release
    t, mask = release_target_and_mask(params, disp, 32)
    assert bool(mask[1, 4, 4]) and not bool(mask[0, 4, 4]) and not bool(mask[0, 2, 2])
    for from_logits, x in ((False, prob), (True, logits)):
        logp = torch.log_softmax(x, 1) if from_logits else torch.log(x)
        per_ref = torch.where(mask, -(t * logp).sum(1), 0.0)
        per = mixture_laplacian_ce(
            x, params, disp, preset="official", from_logits=from_logits, reduction="none"
        )
        torch.testing.assert_close(per, per_ref, rtol=1e-10, atol=1e-12)
        got = MixtureLaplacianCE(32, preset="official", from_logits=from_logits)(x, params, disp)
        torch.testing.assert_close(got, per_ref.sum() / mask.sum(), rtol=1e-10, atol=1e-12)
    # It is the release's label correction followed by rendering.
    corrected = official_label_correction(params, disp)
    assert torch.equal(corrected[:, 0, 1][torch.isfinite(disp)], disp[torch.isfinite(disp)])
    with pytest.raises(
        ValueError,
        match=r"disp: preset='official' needs the ground-truth disparity \(B, H, W\), got None",
    ):
        mixture_laplacian_ce(prob, params, preset="official")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_official_sum_test_is_the_release_isclose_to_the_last_bit(dtype):
    """The written-out ``|s - 1| <= atol + rtol`` decides like ``torch.isclose`` on every value
    near the tolerance (each side, 60 representable steps), at 0, 1, NaN and infinity."""
    from midas_loss.official.loss import NORM_RANGE, OFFICIAL_SUM_ATOL, official_sum_ok

    edge = torch.tensor(1.0, dtype=dtype) + torch.tensor(OFFICIAL_SUM_ATOL + 1e-5, dtype=dtype)
    steps = [torch.stack([edge, 2 - edge])]
    for towards in (10.0, -10.0):
        x = steps[0]
        for _ in range(60):
            x = torch.nextafter(x, torch.full_like(x, towards))
            steps.append(x)
    s = torch.cat([*steps, torch.tensor([0.0, 1.0, float("nan"), float("inf")], dtype=dtype)])
    totals = torch.cat([s * 1e3, s * 1e-3, s])  # s above, below and inside the clamp range
    ref_s = totals / totals.clamp(*NORM_RANGE)
    ref = torch.isclose(ref_s, torch.ones_like(ref_s), rtol=1e-5, atol=OFFICIAL_SUM_ATOL)
    assert 0 < int(ref.sum()) < len(ref)
    assert torch.equal(official_sum_ok(totals), ref)


# ---------------------------------------------------------------------------------------------
# LaplacianCE


@pytest.mark.parametrize("from_logits", [False, True])
def test_laplacian_ce_equals_single_mode_mixture(from_logits):
    prob, logits, _, disp = make_case(d=30, h=6, w=5)
    x = logits if from_logits else prob
    finite = torch.isfinite(disp)
    single = torch.stack(
        [finite.double(), torch.where(finite, disp, 0.0), torch.full_like(disp, 0.8)], 1
    )[:, None]
    a = laplacian_ce(x, disp, from_logits=from_logits)
    b = mixture_laplacian_ce(x, single, disp, from_logits=from_logits)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # and the plain softmax(-|d - disp| / 0.8) target
    bins = torch.arange(30, dtype=torch.float64).view(1, 30, 1, 1)
    t = torch.softmax(-(bins - torch.where(finite, disp, 0.0)[:, None]).abs() / 0.8, 1)
    torch.testing.assert_close(
        a, reference_ce(x, t, disp, from_logits=from_logits), rtol=1e-12, atol=1e-12
    )
    m = LaplacianCE(30, from_logits=from_logits)
    torch.testing.assert_close(m(x, disp), a)
    torch.testing.assert_close(
        LaplacianCE(30, 2.0, from_logits=from_logits, reduction="sum")(x, disp),
        laplacian_ce(x, disp, scale=2.0, from_logits=from_logits, reduction="sum"),
    )
    assert "scale=0.8" in repr(m)


def test_laplacian_ce_gradcheck_and_small_scale():
    _, logits, _, disp = make_case(d=9, h=3, w=4)
    x = logits.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda x: laplacian_ce([x, x], disp, from_logits=True, weights=(1.0, 0.5)), (x,)
    )
    # A scale below MIN_SCALE is used as given.
    t_small = laplacian_ce(torch.softmax(logits, 1), disp, scale=1e-4)
    assert torch.isfinite(t_small)


def test_laplacian_ce_half_precision():
    _, logits, _, disp = make_case(d=48, h=4, w=4, dtype=torch.float32)
    for dtype in (torch.float16, torch.bfloat16):
        x = torch.softmax(logits * 30, 1).to(dtype).requires_grad_()
        loss = LaplacianCE(48)(x, disp)
        loss.backward()
        assert torch.isfinite(loss) and bool(torch.isfinite(x.grad).all())


# ---------------------------------------------------------------------------------------------
# modules and errors


def test_module_matches_function():
    prob, logits, params, disp = make_case()
    mask = torch.rand(disp.shape) > 0.3
    for from_logits, x in ((False, prob), (True, logits)):
        for reduction in ("mean", "sum", "none"):
            m = MixtureLaplacianCE(24, from_logits=from_logits, reduction=reduction)
            torch.testing.assert_close(
                m(x, params, disp, mask),
                mixture_laplacian_ce(
                    x, params, disp, mask, from_logits=from_logits, reduction=reduction
                ),
            )
    m = MixtureLaplacianCE(24, weights=PSMNET_WEIGHTS)
    torch.testing.assert_close(
        m([prob] * 3, params, disp),
        mixture_laplacian_ce([prob] * 3, params, disp, weights=PSMNET_WEIGHTS),
    )
    assert "num_bins=24" in repr(m) and "preset='paper'" in repr(m)


def test_input_errors():
    prob, _, params, disp = make_case()
    with pytest.raises(
        ValueError,
        match=r"pred: expected D = num_bins = 32 bins in dim 1 of \(B, D, H, W\), got shape \(2, 24, 5, 4\)",
    ):
        MixtureLaplacianCE(32)(prob, params, disp)
    with pytest.raises(ValueError, match=r"pred: expected D = num_bins = 32"):
        LaplacianCE(32)(prob, disp)
    with pytest.raises(
        ValueError, match=r"pred: expected a 4-D tensor \(B, D, H, W\), got shape \(24, 5, 4\)"
    ):
        mixture_laplacian_ce(prob[0], params, disp)
    with pytest.raises(
        ValueError,
        match=r"pred\[1\]: expected the shape of pred\[0\], \(B, D, H, W\) = \(2, 24, 5, 4\), got \(2, 24, 5, 3\)",
    ):
        mixture_laplacian_ce([prob, prob[..., :3]], params, disp)
    with pytest.raises(ValueError, match=r"pred: expected a volume .* got an empty sequence"):
        mixture_laplacian_ce([], params, disp)
    with pytest.raises(TypeError, match=r"pred: expected a torch.Tensor"):
        mixture_laplacian_ce("x", params, disp)
    with pytest.raises(TypeError, match=r"pred\[0\]: expected a floating-point tensor"):
        mixture_laplacian_ce([prob.long()], params, disp)
    with pytest.raises(
        ValueError,
        match=r"target: expected mode parameters \(B, K, 3, H, W\) with \(B, H, W\) = \(2, 5, 4\) as in pred, got shape \(2, 3, 3, 5, 3\)",
    ):
        mixture_laplacian_ce(prob, params[..., :3], disp)
    with pytest.raises(
        ValueError,
        match=r"target: expected a dense distribution of the shape of pred, \(B, D, H, W\) = \(2, 24, 5, 4\), got shape \(2, 23, 5, 4\)",
    ):
        mixture_laplacian_ce(prob, prob[:, :23], disp)
    with pytest.raises(
        ValueError,
        match=r"target: expected mode parameters \(B, K, 3, H, W\) or a dense distribution \(B, D, H, W\), got shape \(2, 24, 5\)",
    ):
        mixture_laplacian_ce(prob, prob[..., 0], disp)
    with pytest.raises(ValueError, match=r"target: expected 3 channels \(w, mu, b\)"):
        mixture_laplacian_ce(prob, params[:, :, :2], disp)
    with pytest.raises(
        ValueError, match=r"disp: expected shape \(B, H, W\) = \(2, 5, 4\), got \(2, 5, 3\)"
    ):
        mixture_laplacian_ce(prob, params, disp[..., :3])
    with pytest.raises(
        ValueError, match=r"disp: expected shape \(B, H, W\) = \(2, 5, 4\), got \(2, 4, 4\)"
    ):
        laplacian_ce(prob, disp[:, :4])
    with pytest.raises(
        TypeError, match=r"valid_mask: expected a torch.bool tensor, got dtype torch.float64"
    ):
        mixture_laplacian_ce(prob, params, disp, disp)
    with pytest.raises(
        ValueError, match=r"reduction: expected one of 'mean', 'sum', 'none', got 'avg'"
    ):
        mixture_laplacian_ce(prob, params, disp, reduction="avg")
    with pytest.raises(ValueError, match=r"reduction: expected one of"):
        MixtureLaplacianCE(24, reduction="max")
    with pytest.raises(ValueError, match=r"preset: expected one of 'paper', 'official', got 'x'"):
        mixture_laplacian_ce(prob, params, disp, preset="x")
    with pytest.raises(ValueError, match=r"scale: expected a value > 0.0, got 0.0"):
        LaplacianCE(24, 0.0)
    with pytest.raises(ValueError, match=r"num_bins: expected a value >= 1, got 0"):
        MixtureLaplacianCE(0)


@pytest.mark.cuda
@pytest.mark.skipif(not CUDA, reason="needs CUDA")
def test_cuda_matches_cpu_without_host_sync():
    _, logits, params, disp = make_case(b=2, k=5, d=64, h=16, w=12, dtype=torch.float32)
    ref = mixture_laplacian_ce(logits, params, disp, from_logits=True)
    x = logits.cuda().requires_grad_()
    pc, dc = params.cuda(), disp.cuda()
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        loss = mixture_laplacian_ce(x, pc, dc, from_logits=True)
        loss.backward()
        empty = mixture_laplacian_ce(
            x, pc, dc, torch.zeros_like(dc, dtype=torch.bool), from_logits=True
        )
    finally:
        torch.cuda.set_sync_debug_mode(0)
    torch.testing.assert_close(loss.cpu(), ref, rtol=1e-5, atol=1e-5)
    assert empty.item() == 0.0


@pytest.mark.parametrize("shape", [(0, 5, 3, 4), (2, 5, 0, 4), (2, 1, 3, 4)])
def test_degenerate_shapes(shape):
    b, d, h, w = shape
    g = torch.Generator().manual_seed(0)
    params = torch.rand(b, 2, 3, h, w, generator=g)
    disp = torch.rand(b, h, w, generator=g) * d
    for from_logits in (False, True):
        x = torch.rand(shape, generator=g).requires_grad_()
        loss = mixture_laplacian_ce(x, params, disp, from_logits=from_logits)
        loss.backward()
        assert torch.isfinite(loss) and x.grad.shape == shape
        ref = reference_ce(
            x.detach().double(), params.double(), disp.double(), from_logits=from_logits
        )
        torch.testing.assert_close(loss.double(), ref, rtol=1e-6, atol=1e-6)
    assert laplacian_ce(x, disp, reduction="none").shape == (b, h, w)


def test_threaded_chunks_match_sequential_and_leave_thread_settings_alone():
    import threading

    prob, logits, params, disp = make_case(d=40, h=12, w=6, dtype=torch.float32)
    before = torch.get_num_threads()
    results = {}
    try:
        for n in (1, 3):
            torch.set_num_threads(n)
            for from_logits, x0 in ((False, prob), (True, logits)):
                x = x0.clone().requires_grad_()
                loss = mixture_laplacian_ce(
                    x, params, disp, from_logits=from_logits, chunk_elements=2 * 3 * 40 * 6
                )
                loss.backward()
                results[n, from_logits] = (loss.detach(), x.grad)
            assert torch.get_num_threads() == n  # the caller's setting is untouched
            seen = []
            t = threading.Thread(target=lambda out=seen: out.append(torch.get_num_threads()))
            t.start()
            t.join()
            assert seen == [n]  # and so is the default of threads started later
    finally:
        torch.set_num_threads(before)
    for from_logits in (False, True):
        torch.testing.assert_close(results[3, from_logits], results[1, from_logits], rtol=0, atol=0)
