"""Textures for the toy scenes: crops of the images scikit-image ships, plus two procedural ones.

The scikit-image images (``skimage.data``; bundled with the package, no download) are loaded
lazily on first use and cached as float32 RGB in [0, 1] together with a small mip-map pyramid
(2x2 box filter per level), so that minified texture lookups do not alias badly. Grey images
are replicated to three channels; the scene generator tints them per surface.

scikit-image is an optional dependency (the ``demo`` extra). Without it the procedural textures
``"noise"`` and ``"stripes"`` still work; asking for any other texture raises an ``ImportError``
that says how to install it.

Texture kinds the method cares about are all represented: repetitive (``brick``,
``checkerboard``, ``stripes``, ``text``, ``page``), stochastic (``grass``, ``gravel``,
``noise``), weak/low-contrast (``moon``, ``colorwheel``, ``hubble_deep_field``) and photos.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from ..core.checks import check_choice

__all__ = [
    "DEFAULT_TEXTURES",
    "PROCEDURAL_TEXTURES",
    "SKIMAGE_TEXTURES",
    "available_textures",
    "load_texture",
    "sample_texture",
]

#: Texture name -> ``skimage.data`` function name.
_SKIMAGE_FUNCS: dict[str, str] = {
    "brick": "brick",
    "grass": "grass",
    "gravel": "gravel",
    "checkerboard": "checkerboard",
    "text": "text",
    "page": "page",
    "astronaut": "astronaut",
    "coffee": "coffee",
    "chelsea": "chelsea",
    "rocket": "rocket",
    "camera": "camera",
    "coins": "coins",
    "moon": "moon",
    "clock": "clock",
    "colorwheel": "colorwheel",
    "immunohistochemistry": "immunohistochemistry",
    "hubble_deep_field": "hubble_deep_field",
}

#: Names of the textures read from ``skimage.data``.
SKIMAGE_TEXTURES: tuple[str, ...] = tuple(_SKIMAGE_FUNCS)
#: Names of the textures computed here (no scikit-image needed).
PROCEDURAL_TEXTURES: tuple[str, ...] = ("noise", "stripes")
#: The set the scene generator draws from by default.
DEFAULT_TEXTURES: tuple[str, ...] = SKIMAGE_TEXTURES + PROCEDURAL_TEXTURES

_PYRAMID_LEVELS = 4
_INSTALL_HINT = (
    "the toy textures and the Motorcycle pair need scikit-image: "
    "pip install 'midas-loss[demo]' (or pip install scikit-image)"
)


def available_textures() -> tuple[str, ...]:
    """Names of all textures :func:`load_texture` knows (whether or not scikit-image is installed)."""
    return DEFAULT_TEXTURES


def _skimage_data():  # lazy optional import
    try:
        import skimage.data as data
    except ImportError as e:
        raise ImportError(_INSTALL_HINT) from e
    return data


def _procedural(name: str) -> np.ndarray:
    """Deterministic procedural textures (independent of any global RNG)."""
    rng = np.random.default_rng(20250 if name == "noise" else 20251)
    size = 256
    if name == "noise":
        # Multi-octave value noise, each octave bilinearly upsampled; periodic so it tiles.
        out = np.zeros((size, size, 3), np.float64)
        amp_total = 0.0
        for octave, amp in ((8, 1.0), (16, 0.6), (32, 0.4), (64, 0.3), (128, 0.2)):
            grid = rng.random((octave, octave, 3))
            coords = np.arange(size) * (octave / size)
            i0 = np.floor(coords).astype(np.int64)
            f = (coords - i0)[:, None]
            i1 = (i0 + 1) % octave
            rows = grid[i0] * (1 - f)[..., None] + grid[i1] * f[..., None]
            cols = rows[:, i0] * (1 - f.T)[..., None] + rows[:, i1] * f.T[..., None]
            out += amp * cols
            amp_total += amp
        out /= amp_total
        out = (out - out.min()) / (out.max() - out.min())
    else:  # "stripes": vertical stripes with a slowly varying period (repetitive along x).
        x = np.arange(size, dtype=np.float64)
        phase = 2 * np.pi * x / 9.0 + 0.8 * np.sin(2 * np.pi * x / size)
        col = 0.5 + 0.45 * np.sign(np.sin(phase)) * np.abs(np.sin(phase)) ** 0.3
        y_mod = 0.05 * np.sin(2 * np.pi * np.arange(size) / 64.0)[:, None]
        grey = np.clip(col[None, :] + y_mod, 0.0, 1.0)
        tint = 0.6 + 0.4 * rng.random(3)
        out = grey[..., None] * tint
    return out.astype(np.float32)


def _as_rgb_float(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype == np.bool_:
        a = a.astype(np.float32)
    elif np.issubdtype(a.dtype, np.integer):
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max)
    else:
        a = a.astype(np.float32)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    elif a.shape[2] == 4:
        a = a[..., :3]
    return np.ascontiguousarray(np.clip(a, 0.0, 1.0))


@functools.cache
def _pyramid(name: str) -> tuple[np.ndarray, ...]:
    if name in PROCEDURAL_TEXTURES:
        base = _procedural(name)
    else:
        data = _skimage_data()
        base = _as_rgb_float(getattr(data, _SKIMAGE_FUNCS[name])())
    levels = [base]
    for _ in range(_PYRAMID_LEVELS - 1):
        prev = levels[-1]
        h, w = (prev.shape[0] // 2) * 2, (prev.shape[1] // 2) * 2
        if h < 8 or w < 8:
            break
        p = prev[:h, :w]
        levels.append(
            np.ascontiguousarray(
                0.25 * (p[0::2, 0::2] + p[1::2, 0::2] + p[0::2, 1::2] + p[1::2, 1::2])
            )
        )
    for lev in levels:
        lev.setflags(write=False)
    return tuple(levels)


def load_texture(name: str, level: int = 0) -> np.ndarray:
    """One texture image, float32 RGB in [0, 1] (cached; the returned array is read-only).

    Args:
        name: One of :func:`available_textures`.
        level: Mip-map level (0 = full resolution, each level halves both sides with a 2x2 box
            filter); clamped to the coarsest level available.

    Returns:
        The texture.

    Raises:
        ImportError: scikit-image is missing and ``name`` is one of its images.
        ValueError: Unknown ``name`` or negative ``level``.

    Shape:
        - output: (H_t, W_t, 3)
    """
    check_choice("name", name, DEFAULT_TEXTURES)
    if isinstance(level, bool) or not isinstance(level, int) or level < 0:
        raise ValueError(f"level: expected an integer >= 0, got {level!r}")
    levels = _pyramid(name)
    return levels[min(level, len(levels) - 1)]


def _reflect(coord: np.ndarray, size: int) -> np.ndarray:
    """Mirror-reflect continuous coordinates into [0, size - 1] (seamless tiling)."""
    if size == 1:
        return np.zeros_like(coord)
    period = 2.0 * (size - 1)
    c = np.mod(coord, period)
    return np.where(c > size - 1, period - c, c)


def sample_texture(texture: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a texture at continuous coordinates, mirror-reflected at the borders.

    Pixel ``(row, col)`` of the texture has its centre at ``(v, u) = (row, col)``.

    Args:
        texture: An (H_t, W_t, C) float array.
        u: Column coordinates, any shape.
        v: Row coordinates, same shape as ``u``.

    Returns:
        float32 samples.

    Shape:
        - texture: (H_t, W_t, C)
        - u, v: (...)
        - output: (..., C)
    """
    t = np.asarray(texture)
    if t.ndim != 3:
        raise ValueError(f"texture: expected an array (H_t, W_t, C), got shape {tuple(t.shape)}")
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if u.shape != v.shape:
        raise ValueError(f"u, v: expected equal shapes, got {tuple(u.shape)} and {tuple(v.shape)}")
    h, w, c = t.shape
    uu = _reflect(u.ravel(), w)
    vv = _reflect(v.ravel(), h)
    x0 = np.minimum(np.floor(uu).astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(np.floor(vv).astype(np.int64), max(h - 2, 0))
    fx = (uu - x0).astype(np.float32)[:, None]
    fy = (vv - y0).astype(np.float32)[:, None]
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    flat = t.reshape(h * w, c)
    top = flat[y0 * w + x0] * (1 - fx) + flat[y0 * w + x1] * fx
    bottom = flat[y1 * w + x0] * (1 - fx) + flat[y1 * w + x1] * fx
    out = top * (1 - fy) + bottom * fy
    return out.reshape(*u.shape, c).astype(np.float32, copy=False)


def _validate_names(name: str, names: Sequence[str]) -> tuple[str, ...]:
    """A non-empty tuple of known texture names (used by the scene configuration)."""
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise TypeError(f"{name}: expected a sequence of texture names, got {type(names).__name__}")
    out = tuple(names)
    if not out:
        raise ValueError(f"{name}: expected at least one texture name, got none")
    for i, n in enumerate(out):
        check_choice(f"{name}[{i}]", n, DEFAULT_TEXTURES)
    return out
