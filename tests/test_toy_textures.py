"""Tests of the toy textures (midas_loss.toy.textures)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from midas_loss.toy import textures
from midas_loss.toy.textures import (
    DEFAULT_TEXTURES,
    PROCEDURAL_TEXTURES,
    SKIMAGE_TEXTURES,
    available_textures,
    load_texture,
    sample_texture,
)


def _ref_bilinear(tex: np.ndarray, u: float, v: float) -> np.ndarray:
    """Mirror-reflect (period 2 (n - 1)) then bilinear, one point at a time."""
    h, w, _ = tex.shape

    def reflect(c: float, n: int) -> float:
        p = 2 * (n - 1)
        c = c % p
        return p - c if c > n - 1 else c

    uu, vv = reflect(u, w), reflect(v, h)
    x0, y0 = min(int(np.floor(uu)), w - 2), min(int(np.floor(vv)), h - 2)
    fx, fy = uu - x0, vv - y0
    return (
        tex[y0, x0] * (1 - fx) * (1 - fy)
        + tex[y0, x0 + 1] * fx * (1 - fy)
        + tex[y0 + 1, x0] * (1 - fx) * fy
        + tex[y0 + 1, x0 + 1] * fx * fy
    )


def test_sample_texture_matches_reference() -> None:
    rng = np.random.default_rng(0)
    tex = rng.random((7, 9, 3)).astype(np.float32)
    u = rng.uniform(-30, 40, size=(5, 6))
    v = rng.uniform(-20, 30, size=(5, 6))
    out = sample_texture(tex, u, v)
    assert out.shape == (5, 6, 3) and out.dtype == np.float32
    for i in range(5):
        for j in range(6):
            np.testing.assert_allclose(out[i, j], _ref_bilinear(tex, u[i, j], v[i, j]), atol=1e-5)
    # integer coordinates hit pixel centres exactly
    np.testing.assert_array_equal(
        sample_texture(tex, np.array([3.0]), np.array([2.0]))[0], tex[2, 3]
    )
    # reflection is continuous at the border: u = -0.5 mirrors to 0.5
    np.testing.assert_allclose(
        sample_texture(tex, np.array([-0.5]), np.array([1.0])),
        sample_texture(tex, np.array([0.5]), np.array([1.0])),
        atol=1e-6,
    )


@pytest.mark.parametrize("name", PROCEDURAL_TEXTURES)
def test_procedural_textures_without_skimage(name: str, monkeypatch) -> None:
    textures._pyramid.cache_clear()  # recompute, not a cached copy
    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    tex = load_texture(name)
    assert tex.dtype == np.float32 and tex.shape[2] == 3
    assert tex.min() >= 0 and tex.max() <= 1 and tex.std() > 0.05
    assert not tex.flags.writeable


def test_missing_skimage_raises_helpful_import_error(monkeypatch) -> None:
    textures._pyramid.cache_clear()
    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    try:
        with pytest.raises(ImportError, match=r"pip install 'midas-loss\[demo\]'"):
            load_texture("brick")
    finally:
        textures._pyramid.cache_clear()


def test_pyramid_levels() -> None:
    base = load_texture("noise", 0)
    one = load_texture("noise", 1)
    assert one.shape[:2] == (base.shape[0] // 2, base.shape[1] // 2)
    np.testing.assert_allclose(one[3, 5], base[6:8, 10:12].mean(axis=(0, 1)), atol=1e-6)
    assert load_texture("noise", 99).shape == load_texture("noise", 3).shape


def test_validation() -> None:
    with pytest.raises(ValueError, match="name: expected one of"):
        load_texture("nope")
    with pytest.raises(ValueError, match="level: expected an integer >= 0"):
        load_texture("noise", -1)
    with pytest.raises(ValueError, match="u, v: expected equal shapes"):
        sample_texture(np.zeros((4, 4, 3)), np.zeros(3), np.zeros(4))
    assert set(available_textures()) == set(DEFAULT_TEXTURES)


def test_skimage_textures_load() -> None:
    pytest.importorskip("skimage")
    for name in SKIMAGE_TEXTURES:
        tex = load_texture(name)
        assert tex.ndim == 3 and tex.shape[2] == 3 and tex.dtype == np.float32, name
        assert tex.min() >= 0 and tex.max() <= 1, name
        assert min(tex.shape[:2]) >= 100, name
