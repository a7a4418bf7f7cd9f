"""paired_random_crop and scale_target."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from midas_loss.io import paired_random_crop, random_crop_offset, scale_target


def coords(h: int, w: int) -> torch.Tensor:
    y, x = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return (y * 1000 + x).float()


def test_one_offset_for_all_four() -> None:
    h, w = 17, 23
    c = coords(h, w)
    left = c.expand(3, h, w)
    right = c.expand(3, h, w) + 0.5
    disp = c
    target = c.expand(4, 3, h, w)
    g = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(30):
        lc, rc, dc, tc = paired_random_crop(left, right, disp, target, (5, 7), g)
        assert (
            lc.shape == (3, 5, 7)
            and rc.shape == (3, 5, 7)
            and dc.shape == (5, 7)
            and tc.shape == (4, 3, 5, 7)
        )
        top, lft = int(dc[0, 0]) // 1000, int(dc[0, 0]) % 1000
        torch.testing.assert_close(dc, c[top : top + 5, lft : lft + 7])
        torch.testing.assert_close(lc, dc.expand(3, 5, 7))
        torch.testing.assert_close(rc, dc.expand(3, 5, 7) + 0.5)
        torch.testing.assert_close(tc, dc.expand(4, 3, 5, 7))
        seen.add((top, lft))
    assert len(seen) > 10  # offsets vary
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert random_crop_offset(h, w, (5, 7), g1) == random_crop_offset(h, w, (5, 7), g2)
    _, _, _, none = paired_random_crop(left, right, disp, None, (h, w), g)
    assert none is None


def test_offsets_cover_the_whole_range() -> None:
    g = torch.Generator().manual_seed(1)
    offs = {random_crop_offset(4, 3, (2, 2), g) for _ in range(200)}
    assert offs == {(t, lf) for t in range(3) for lf in range(2)}


def test_crop_errors() -> None:
    a = torch.zeros(3, 8, 8)
    with pytest.raises(
        ValueError, match=r"disp: expected the image size of left \(H, W\) = \(8, 8\), got \(8, 7\)"
    ):
        paired_random_crop(a, a, torch.zeros(8, 7), None, (4, 4))
    with pytest.raises(ValueError, match="no larger than the image 8x8, got 9x4"):
        paired_random_crop(a, a, torch.zeros(8, 8), None, (9, 4))
    with pytest.raises(TypeError, match=r"right: expected a torch\.Tensor"):
        paired_random_crop(a, np.zeros((3, 8, 8)), torch.zeros(8, 8), None, (4, 4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"size: expected \(height, width\)"):
        paired_random_crop(a, a, torch.zeros(8, 8), None, (4,))  # type: ignore[arg-type]


def reference_scale(p: np.ndarray, fx: float) -> np.ndarray:
    out = p.copy()
    k, _, h, w = p.shape
    for s in range(k):
        for y in range(h):
            for x in range(w):
                if p[s, 0, y, x] > 0:
                    out[s, 1, y, x] = p[s, 1, y, x] * fx
                    out[s, 2, y, x] = p[s, 2, y, x] * fx
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
def test_scale_target_matches_reference(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(2)
    p = torch.rand(3, 3, 4, 5, generator=g, dtype=torch.float64) * 10
    p[2, 0], p[2, 1], p[2, 2] = 0, 0, 1  # empty slot
    got = scale_target(p.to(dtype), 0.5)
    assert got.dtype == dtype and got.shape == p.shape
    ref = reference_scale(p.to(dtype).double().numpy(), 0.5)
    np.testing.assert_allclose(
        got.double().numpy(), ref, rtol=1e-2 if dtype in (torch.float16, torch.bfloat16) else 1e-12
    )
    assert bool((got[2, 2] == 1).all() and (got[2, 1] == 0).all())
    batched = scale_target(p[None].expand(2, -1, -1, -1, -1), 2.0)
    torch.testing.assert_close(batched[1], scale_target(p, 2.0))


def test_scale_target_resample() -> None:
    p = torch.zeros(1, 3, 2, 4)
    p[0, 0] = 1
    p[0, 1] = torch.arange(8.0).view(2, 4) + 1
    p[0, 2] = 1
    got = scale_target(p, 0.5, size=(2, 2))
    assert got.shape == (1, 3, 2, 2)
    torch.testing.assert_close(
        got[0, 1], torch.tensor([[2.0, 4.0], [6.0, 8.0]]) * 0.5
    )  # pixel centres: source cols 1, 3
    torch.testing.assert_close(got[0, 2], torch.full((2, 2), 0.5))
    with pytest.raises(ValueError, match="fx"):
        scale_target(p, 0.0)
    with pytest.raises(
        ValueError, match=r"params: expected shape \(B, K, 3, H, W\) or \(K, 3, H, W\)"
    ):
        scale_target(p[0], 1.0)
    with pytest.raises(TypeError, match="floating"):
        scale_target(p.long(), 1.0)
