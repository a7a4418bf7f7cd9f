"""Random toy scenes: :func:`sample_scene` draws a :class:`~midas_loss.toy.geometry.Scene` from a
:class:`~midas_loss.toy.geometry.SceneConfig`, deterministically from a seed (a ``numpy``
Generator); :func:`make_pair` also renders it.
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import (
    Photometric,
    Plane,
    Scene,
    SceneConfig,
    Shape,
    Surface,
    SurfaceTexture,
    ToyPair,
)
from .rendering import render_scene
from .textures import load_texture

__all__ = ["make_pair", "sample_scene"]

_GREY_TEXTURES = frozenset(
    {"brick", "grass", "gravel", "checkerboard", "text", "page", "camera", "coins", "moon", "clock"}
)


def _as_rng(seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(
            f"seed: expected a non-negative int or a numpy Generator, got {type(seed).__name__}"
        )
    if seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    return np.random.default_rng(int(seed))


def _fit_plane(
    rng: np.random.Generator,
    cfg: SceneConfig,
    center: tuple[float, float],
    d_center: float,
    slant: float,
) -> Plane:
    """A plane through (center, d_center) with random slopes shrunk so that its disparity stays
    inside ``cfg.disp_range`` over the whole image."""
    lo, hi = cfg.disp_range
    a, b = rng.uniform(-slant, slant, size=2)
    xc, yc = center
    # Largest excursion from d_center over the image rectangle (corners).
    dx = max(abs(0 - xc), abs(cfg.width - 1 - xc))
    dy = max(abs(0 - yc), abs(cfg.height - 1 - yc))
    excursion = abs(a) * dx + abs(b) * dy
    room = min(d_center - lo, hi - d_center)
    if excursion > room:
        k = max(room, 0.0) / excursion
        a, b = a * k, b * k
    return Plane(float(a), float(b), float(d_center - a * xc - b * yc))


def _sample_texture(rng: np.random.Generator, cfg: SceneConfig) -> SurfaceTexture:
    name = str(cfg.textures[int(rng.integers(len(cfg.textures)))])
    lo, hi = cfg.texture_scale
    scale = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    level = max(0, min(3, math.floor(math.log2(scale))))  # minify through the mip-map
    scale /= 2.0**level
    tex = load_texture(name, level)
    origin = (float(rng.uniform(0, tex.shape[1])), float(rng.uniform(0, tex.shape[0])))
    angle = 0.0 if rng.random() < 0.5 else float(rng.uniform(-math.pi, math.pi))
    if name in _GREY_TEXTURES or name == "stripes":
        tint = rng.uniform(0.45, 1.0, size=3)
        tint = tint / tint.max() * rng.uniform(0.7, 1.0)
    else:
        tint = rng.uniform(0.85, 1.15, size=3)
    if rng.random() < cfg.weak_texture_prob:
        contrast = float(rng.uniform(0.05, 0.3))
    else:
        contrast = float(rng.uniform(0.7, 1.2))
    return SurfaceTexture(
        name=name,
        level=level,
        origin=origin,
        scale=scale,
        angle=angle,
        tint=(float(tint[0]), float(tint[1]), float(tint[2])),
        contrast=contrast,
    )


def _sample_shape(rng: np.random.Generator, cfg: SceneConfig) -> Shape:
    kind = str(cfg.shapes[int(rng.integers(len(cfg.shapes)))])
    h, w = cfg.height, cfg.width
    cx = float(rng.uniform(-0.05 * w, 1.05 * w))
    cy = float(rng.uniform(0.0, h - 1))
    r = float(rng.uniform(*cfg.object_size)) * min(h, w)
    r = max(r, 1.5)
    angle = float(rng.uniform(0.0, math.pi))
    if kind == "polygon":
        nv = int(rng.integers(3, 9))
        theta = np.sort(rng.uniform(0.0, 2 * math.pi, size=nv))
        radii = r * rng.uniform(0.45, 1.0, size=nv)
        verts = tuple(
            (float(cx + rr * math.cos(t + angle)), float(cy + rr * math.sin(t + angle)))
            for t, rr in zip(theta, radii, strict=True)
        )
        return Shape("polygon", vertices=verts)
    if kind == "rectangle" and rng.random() < cfg.thin_prob:
        aspect = float(rng.uniform(4.0, 8.0))
        rx, ry = r, r / aspect
    else:
        aspect = float(math.exp(rng.uniform(-0.7, 0.7)))
        rx, ry = r * aspect, r / aspect
    return Shape(kind, center=(cx, cy), radii=(max(rx, 0.75), max(ry, 0.75)), angle=angle)  # type: ignore[arg-type]


def _sample_photometric(rng: np.random.Generator, cfg: SceneConfig) -> Photometric:
    g = rng.uniform(*cfg.gain)
    gain = g * (1.0 + rng.uniform(-0.05, 0.05, size=3))
    glo, ghi = cfg.gamma
    return Photometric(
        gain=(float(gain[0]), float(gain[1]), float(gain[2])),
        bias=float(rng.uniform(*cfg.bias)),
        gamma=float(math.exp(rng.uniform(math.log(glo), math.log(ghi)))),
        noise_std=float(rng.uniform(*cfg.noise_std)),
        noise_seed=int(rng.integers(2**31)),
    )


def sample_scene(seed: int | np.random.Generator, config: SceneConfig | None = None) -> Scene:
    """Draw a random scene.

    Args:
        seed: A non-negative integer (``numpy.random.default_rng(seed)``) or a Generator.
        config: The scene distribution (default :class:`SceneConfig`).

    Returns:
        The scene description; render it with :func:`render_scene`.
    """
    cfg = SceneConfig() if config is None else config
    if not isinstance(cfg, SceneConfig):
        raise TypeError(f"config: expected a SceneConfig, got {type(cfg).__name__}")
    rng = _as_rng(seed)
    lo, hi = cfg.disp_range
    h, w = cfg.height, cfg.width
    center = ((w - 1) / 2.0, (h - 1) / 2.0)

    surfaces: list[Surface] = []
    d_bg = float(rng.uniform(lo, lo + 0.5 * (hi - lo)))
    bg = _fit_plane(rng, cfg, center, d_bg, cfg.max_slant)
    surfaces.append(Surface(bg, Shape("full"), _sample_texture(rng, cfg)))

    if rng.random() < cfg.ground_prob:
        # A plane that meets the background along a line through (xc, y_h) and comes closer
        # towards the bottom; the depth test shows it only below that line.
        y_h = float(rng.uniform(0.35, 0.8) * (h - 1))
        xc = center[0]
        d_h = bg.a * xc + bg.b * y_h + bg.c
        da = float(rng.uniform(-0.3, 0.3) * cfg.max_slant)
        db = float(rng.uniform(0.3, 1.0))
        corners = [(0.0, h - 1.0), (w - 1.0, h - 1.0), (0.0, 0.0), (w - 1.0, 0.0)]
        worst = max(bg.a * x + bg.b * y + bg.c + da * (x - xc) + db * (y - y_h) for x, y in corners)
        if worst > hi:
            # shrink the difference plane (da, db) about the crease point
            peak = max(da * (x - xc) + db * (y - y_h) for x, y in corners)
            base = min(hi - (bg.a * x + bg.b * y + bg.c) for x, y in corners)
            k = max(base, 0.0) / peak if peak > 0 else 0.0
            da, db = da * k, db * k
        ground = Plane(bg.a + da, bg.b + db, d_h - (bg.a + da) * xc - (bg.b + db) * y_h)
        surfaces.append(Surface(ground, Shape("full"), _sample_texture(rng, cfg)))

    n_obj = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
    for _ in range(n_obj):
        shape = _sample_shape(rng, cfg)
        if shape.kind == "polygon":
            pts = np.asarray(shape.vertices)
            oc = (float(pts[:, 0].mean()), float(pts[:, 1].mean()))
        else:
            oc = shape.center
        behind = bg.a * oc[0] + bg.b * oc[1] + bg.c
        d_lo = min(behind + 1.0, hi)
        d_obj = float(rng.uniform(d_lo, hi))
        plane = _fit_plane(rng, cfg, oc, d_obj, 0.5 * cfg.max_slant)
        surfaces.append(Surface(plane, shape, _sample_texture(rng, cfg)))

    left_p = _sample_photometric(rng, cfg) if cfg.photometric else None
    right_p = _sample_photometric(rng, cfg) if cfg.photometric else None
    return Scene(h, w, tuple(surfaces), left_p, right_p)


def make_pair(
    seed: int | np.random.Generator, config: SceneConfig | None = None, *, occlusion: bool = True
) -> ToyPair:
    """Draw and render one random stereo pair (:func:`sample_scene` + :func:`render_scene`).

    Args:
        seed: A non-negative integer or a numpy Generator; equal seeds give equal pairs.
        config: The scene distribution (default :class:`SceneConfig`).
        occlusion: Compute the occlusion mask.

    Returns:
        A :class:`ToyPair`.

    Shape:
        - left, right: (3, H, W)
        - disparity, occlusion: (H, W)
    """
    return render_scene(sample_scene(seed, config), occlusion=occlusion)
