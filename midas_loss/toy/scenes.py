"""Procedural stereo scenes with exact disparity, for examples, tests and the mini-pipeline.

A scene is a background plane, optionally a ground plane, and a few occluding objects
(rectangles, ellipses, star-shaped polygons), each on its own slanted plane and painted with a
texture (see :mod:`midas_loss.toy.textures`). Everything is described in the left camera's
pixel coordinates: a surface is the set of left-image points ``(x, y)`` inside its shape, its
disparity is the plane ``d(x, y) = a x + b y + c``, and its texture is a fixed affine map of
``(x, y)``. The right view sees the point ``(x, y)`` at ``x_right = x - d(x, y)`` (same row).

Both views are **ray-cast** per pixel, so neither has holes:

* left pixel ``(x, y)``: every surface whose shape contains ``(x, y)`` is a candidate; the one
  with the largest disparity (the closest) wins.
* right pixel ``(x_r, y)``: on a plane, ``x_r = x - (a x + b y + c)`` has the unique solution
  ``x = (x_r + b y + c) / (1 - a)`` (planes keep ``|a| < 1``); the surface is a candidate if that
  point lies inside its shape, and again the largest disparity wins. Its texture is looked up
  at the continuous point ``(x, y)``, so a point has the same (pre-photometric) colour in both
  views.

A left pixel is **occluded** when its match ``x - d`` lies left of the right image
(``x - d < 0``) or when a surface with a larger disparity covers ``(x - d, y)`` in the right
view; both are tested exactly with the same ray casting, at the continuous position.

Per-view photometric changes (channel gains, bias, gamma, Gaussian noise) are applied last,
independently in each view. Everything is deterministic from a seed (a ``numpy`` Generator);
the scene description (:class:`Scene`) is plain data, so tests can re-render it by other means.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..core.checks import check_choice, check_number
from .textures import DEFAULT_TEXTURES, _validate_names, load_texture, sample_texture

__all__ = [
    "Photometric",
    "Plane",
    "Scene",
    "SceneConfig",
    "Shape",
    "ShapeKind",
    "Surface",
    "SurfaceTexture",
    "ToyPair",
    "ToyStereoDataset",
    "make_pair",
    "render_scene",
    "sample_scene",
    "write_toy_dataset",
]

ShapeKind = Literal["full", "rectangle", "ellipse", "polygon"]
_OBJECT_SHAPES: tuple[str, ...] = ("rectangle", "ellipse", "polygon")
_GREY_TEXTURES = frozenset(
    {"brick", "grass", "gravel", "checkerboard", "text", "page", "camera", "coins", "moon", "clock"}
)
_OCCLUSION_TOL = 1e-6  # px; planes in float64, so exact up to rounding


# ----------------------------------------------------------------------------------------------
# Scene description (plain data)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Plane:
    """Disparity plane ``d(x, y) = a * x + b * y + c`` in left-image pixel coordinates.

    ``x`` is the column and ``y`` the row of a pixel centre. ``|a| < 1`` is required (so that a
    right-image pixel sees each plane at exactly one point).
    """

    a: float
    b: float
    c: float

    def __post_init__(self) -> None:
        for n in ("a", "b", "c"):
            check_number(f"Plane.{n}", getattr(self, n))
        if not abs(self.a) < 1.0:
            raise ValueError(f"Plane.a: expected |a| < 1 (disparity slope along x), got {self.a!r}")


@dataclass(frozen=True)
class Shape:
    """Region of a surface in left-image coordinates.

    Attributes:
        kind: ``"full"`` (the whole plane: background, ground), ``"rectangle"``, ``"ellipse"``
            or ``"polygon"``.
        center: ``(cx, cy)`` (column, row) of a rectangle or ellipse.
        radii: Half-sides of a rectangle / semi-axes of an ellipse, ``(rx, ry)`` before rotation.
        angle: Rotation of the rectangle/ellipse in radians (counter-clockwise in (x, y)).
        vertices: Polygon corners ``((x0, y0), (x1, y1), ...)``; the even-odd rule decides
            membership.
    """

    kind: ShapeKind
    center: tuple[float, float] = (0.0, 0.0)
    radii: tuple[float, float] = (1.0, 1.0)
    angle: float = 0.0
    vertices: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        check_choice("Shape.kind", self.kind, ("full", *_OBJECT_SHAPES))
        if self.kind in ("rectangle", "ellipse") and not (self.radii[0] > 0 and self.radii[1] > 0):
            raise ValueError(f"Shape.radii: expected two positive radii, got {self.radii!r}")
        if self.kind == "polygon" and len(self.vertices) < 3:
            raise ValueError(
                f"Shape.vertices: expected at least 3 vertices for a polygon, got {len(self.vertices)}"
            )


@dataclass(frozen=True)
class SurfaceTexture:
    """How a surface is painted: ``colour(x, y) = tint * (m + contrast * (T(u, v) - m))`` with
    ``T`` the texture (mip level ``level``), ``m`` its mean colour and
    ``(u, v) = origin + scale * R(angle) (x, y)``, clipped to [0, 1]."""

    name: str
    level: int = 0
    origin: tuple[float, float] = (0.0, 0.0)
    scale: float = 1.0
    angle: float = 0.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    contrast: float = 1.0

    def __post_init__(self) -> None:
        check_choice("SurfaceTexture.name", self.name, DEFAULT_TEXTURES)
        check_number("SurfaceTexture.scale", self.scale, minimum=0.0, strict_min=True)
        check_number("SurfaceTexture.contrast", self.contrast, minimum=0.0)


@dataclass(frozen=True)
class Surface:
    """A textured planar region."""

    plane: Plane
    shape: Shape
    texture: SurfaceTexture


@dataclass(frozen=True)
class Photometric:
    """Per-view photometric change: ``clip(gain * I ** gamma + bias + noise, 0, 1)`` with
    ``noise ~ N(0, noise_std^2)`` drawn from ``noise_seed``."""

    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    bias: float = 0.0
    gamma: float = 1.0
    noise_std: float = 0.0
    noise_seed: int = 0


@dataclass(frozen=True)
class Scene:
    """A complete scene: image size, surfaces (painted in depth order by the renderer, so their
    order does not matter) and the photometric change of each view (``None`` = identity)."""

    height: int
    width: int
    surfaces: tuple[Surface, ...]
    left_photometric: Photometric | None = None
    right_photometric: Photometric | None = None

    def __post_init__(self) -> None:
        check_number("Scene.height", self.height, minimum=1, integer=True)
        check_number("Scene.width", self.width, minimum=1, integer=True)
        if not self.surfaces:
            raise ValueError("Scene.surfaces: expected at least one surface, got none")
        if not any(s.shape.kind == "full" for s in self.surfaces):
            raise ValueError(
                "Scene.surfaces: expected a surface of kind 'full' (a background) so that every "
                "pixel sees something"
            )


def _check_range(name: str, value: tuple[float, float], *, minimum: float | None = None) -> None:
    if not isinstance(value, Sequence) or len(value) != 2:
        raise TypeError(f"{name}: expected a pair (low, high), got {value!r}")
    lo, hi = value
    check_number(f"{name}[0]", lo, minimum=minimum)
    check_number(f"{name}[1]", hi, minimum=minimum)
    if lo > hi:
        raise ValueError(f"{name}: expected low <= high, got {value!r}")


@dataclass(frozen=True)
class SceneConfig:
    """Distribution of random scenes.

    Attributes:
        height: Image rows.
        width: Image columns.
        disp_range: ``(low, high)``: every surface keeps its disparity in this range over the
            whole image. For a network with D bins keep ``high < D`` (e.g. (2, 44) for D = 48).
        num_objects: Inclusive range of the number of occluding objects.
        shapes: Object shapes to draw from.
        max_slant: Largest disparity slope ``|dd/dx|``, ``|dd/dy|`` of the background (objects
            get half of it); slopes are shrunk further when needed to stay in ``disp_range``.
        ground_prob: Probability of a ground plane (meets the background along a random
            horizon line and comes closer towards the bottom).
        object_size: Range of an object's size (radius) as a fraction of ``min(height, width)``.
        thin_prob: Probability that a rectangle is a thin bar (aspect ratio 4-8).
        textures: Texture names to draw from (see :func:`~midas_loss.toy.textures.available_textures`).
        texture_scale: Range (log-uniform) of texture pixels per image pixel.
        weak_texture_prob: Probability that a surface gets a low contrast (0.05-0.3).
        photometric: Apply per-view photometric changes.
        gain: Range of the per-view gain (each channel jittered by a further +-5 %).
        bias: Range of the per-view additive bias.
        gamma: Range (log-uniform) of the per-view gamma.
        noise_std: Range of the per-view Gaussian noise standard deviation.
    """

    height: int = 64
    width: int = 128
    disp_range: tuple[float, float] = (2.0, 44.0)
    num_objects: tuple[int, int] = (2, 5)
    shapes: tuple[str, ...] = _OBJECT_SHAPES
    max_slant: float = 0.15
    ground_prob: float = 0.3
    object_size: tuple[float, float] = (0.1, 0.4)
    thin_prob: float = 0.2
    textures: tuple[str, ...] = DEFAULT_TEXTURES
    texture_scale: tuple[float, float] = (0.5, 3.0)
    weak_texture_prob: float = 0.2
    photometric: bool = True
    gain: tuple[float, float] = (0.8, 1.2)
    bias: tuple[float, float] = (-0.05, 0.05)
    gamma: tuple[float, float] = (0.8, 1.25)
    noise_std: tuple[float, float] = (0.0, 0.02)

    def __post_init__(self) -> None:
        check_number("height", self.height, minimum=4, integer=True)
        check_number("width", self.width, minimum=4, integer=True)
        _check_range("disp_range", self.disp_range, minimum=0.0)
        if not self.disp_range[1] > self.disp_range[0]:
            raise ValueError(f"disp_range: expected low < high, got {self.disp_range!r}")
        if not isinstance(self.num_objects, Sequence) or len(self.num_objects) != 2:
            raise TypeError(f"num_objects: expected a pair (min, max), got {self.num_objects!r}")
        for i, n in enumerate(self.num_objects):
            check_number(f"num_objects[{i}]", n, minimum=0, integer=True)
        if self.num_objects[0] > self.num_objects[1]:
            raise ValueError(f"num_objects: expected min <= max, got {self.num_objects!r}")
        if isinstance(self.shapes, str) or not self.shapes:
            raise ValueError(
                f"shapes: expected a non-empty sequence of shape names, got {self.shapes!r}"
            )
        for i, s in enumerate(self.shapes):
            check_choice(f"shapes[{i}]", s, _OBJECT_SHAPES)
        check_number("max_slant", self.max_slant, minimum=0.0, maximum=0.5)
        check_number("ground_prob", self.ground_prob, minimum=0.0, maximum=1.0)
        _check_range("object_size", self.object_size, minimum=0.0)
        if not self.object_size[0] > 0:
            raise ValueError(
                f"object_size: expected a positive lower bound, got {self.object_size!r}"
            )
        check_number("thin_prob", self.thin_prob, minimum=0.0, maximum=1.0)
        _validate_names("textures", self.textures)
        _check_range("texture_scale", self.texture_scale, minimum=0.0)
        if not self.texture_scale[0] > 0:
            raise ValueError(
                f"texture_scale: expected a positive lower bound, got {self.texture_scale!r}"
            )
        check_number("weak_texture_prob", self.weak_texture_prob, minimum=0.0, maximum=1.0)
        if not isinstance(self.photometric, bool):
            raise TypeError(f"photometric: expected a bool, got {type(self.photometric).__name__}")
        _check_range("gain", self.gain, minimum=0.0)
        _check_range("bias", self.bias)
        _check_range("gamma", self.gamma, minimum=0.0)
        if not self.gamma[0] > 0:
            raise ValueError(f"gamma: expected a positive lower bound, got {self.gamma!r}")
        _check_range("noise_std", self.noise_std, minimum=0.0)


class ToyPair(NamedTuple):
    """One rendered stereo pair.

    Attributes:
        left: Left image, float32 in [0, 1].
        right: Right image, float32 in [0, 1].
        disparity: Left disparity in pixels, float32, all finite and inside the configured
            ``disp_range`` (``x_right = x_left - disparity``).
        occlusion: True where the left pixel has no match in the right image.

    Shape:
        - left, right: (3, H, W)
        - disparity, occlusion: (H, W)
    """

    left: Tensor
    right: Tensor
    disparity: Tensor
    occlusion: Tensor


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    xs.setflags(write=False)
    ys.setflags(write=False)
    return xs, ys


@functools.cache
def _texture_mean(name: str, level: int) -> np.ndarray:
    return load_texture(name, level).mean(axis=(0, 1), dtype=np.float64).astype(np.float32)


def _inside(shape: Shape, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Membership of the points (x, y) in ``shape`` (vectorised)."""
    if shape.kind == "full":
        return np.ones(x.shape, dtype=bool)
    if shape.kind == "polygon":
        inside = np.zeros(x.shape, dtype=bool)
        verts = shape.vertices
        n = len(verts)
        for i in range(n):  # loop over the few edges, vectorised over the points
            x0, y0 = verts[i]
            x1, y1 = verts[(i + 1) % n]
            if y0 == y1:
                continue
            crosses = (y0 > y) != (y1 > y)
            x_at = x0 + (y - y0) * ((x1 - x0) / (y1 - y0))
            inside ^= crosses & (x < x_at)
        return inside
    cx, cy = shape.center
    ca, sa = math.cos(shape.angle), math.sin(shape.angle)
    dx = x - cx
    dy = y - cy
    u = (ca * dx + sa * dy) / shape.radii[0]
    v = (-sa * dx + ca * dy) / shape.radii[1]
    if shape.kind == "ellipse":
        return u * u + v * v <= 1.0
    return (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0)


def _paint(surface: Surface, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Colours (N, 3) of the surface at left-image points (x, y) (1-D arrays)."""
    t = surface.texture
    tex = load_texture(t.name, t.level)
    ca, sa = math.cos(t.angle), math.sin(t.angle)
    u = t.origin[0] + t.scale * (ca * x - sa * y)
    v = t.origin[1] + t.scale * (sa * x + ca * y)
    col = sample_texture(tex, u, v)
    if t.contrast != 1.0:
        m = _texture_mean(t.name, t.level)
        col = m + np.float32(t.contrast) * (col - m)
    col *= np.asarray(t.tint, dtype=np.float32)
    return col


def _photometric(img: np.ndarray, p: Photometric | None) -> np.ndarray:
    if p is None:
        return img
    out = np.power(np.clip(img, 0.0, 1.0), np.float32(p.gamma))
    out *= np.asarray(p.gain, dtype=np.float32)
    out += np.float32(p.bias)
    if p.noise_std > 0:
        noise = np.random.default_rng(p.noise_seed).standard_normal(img.shape, dtype=np.float32)
        out += np.float32(p.noise_std) * noise
    return out


def _right_hits(scene: Scene, xr: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per surface, the disparity seen along the right-view ray at (xr, y) (-inf where the
    surface is not hit) and the left x of the hit point. Returns (S, ...) arrays."""
    disp = np.empty((len(scene.surfaces), *xr.shape), dtype=np.float64)
    xl = np.empty_like(disp)
    for i, s in enumerate(scene.surfaces):
        p = s.plane
        x_left = (xr + p.b * y + p.c) / (1.0 - p.a)
        xl[i] = x_left
        disp[i] = np.where(_inside(s.shape, x_left, y), x_left - xr, -np.inf)
    return disp, xl


def _render_arrays(scene: Scene, occlusion: bool = True) -> tuple[np.ndarray, ...]:
    h, w = scene.height, scene.width
    xs, ys = _grid(h, w)
    surfaces = scene.surfaces
    n = len(surfaces)

    # Left view: depth test of every surface at every pixel centre.
    d_left = np.empty((n, h, w), dtype=np.float64)
    for i, s in enumerate(surfaces):
        p = s.plane
        d = p.a * xs + p.b * ys + p.c
        d_left[i] = d if s.shape.kind == "full" else np.where(_inside(s.shape, xs, ys), d, -np.inf)
    win_left = d_left.argmax(axis=0)
    disp = np.take_along_axis(d_left, win_left[None], axis=0)[0]

    # Right view: ray casting per right pixel against every plane.
    d_right, xl_right = _right_hits(scene, xs, ys)
    win_right = d_right.argmax(axis=0)

    left = np.empty((h * w, 3), dtype=np.float32)
    right = np.empty((h * w, 3), dtype=np.float32)
    xs_f, ys_f = xs.ravel(), ys.ravel()
    wl, wr = win_left.ravel(), win_right.ravel()
    for i, s in enumerate(surfaces):
        idx = np.flatnonzero(wl == i)
        if idx.size:
            left[idx] = _paint(s, xs_f[idx], ys_f[idx])
        idx = np.flatnonzero(wr == i)
        if idx.size:
            right[idx] = _paint(s, xl_right[i].ravel()[idx], ys_f[idx])
    left_img = np.clip(_photometric(left.reshape(h, w, 3), scene.left_photometric), 0.0, 1.0)
    right_img = np.clip(_photometric(right.reshape(h, w, 3), scene.right_photometric), 0.0, 1.0)

    if occlusion:
        xr = xs - disp
        d_hit, _ = _right_hits(scene, xr, ys)
        occ = (xr < 0) | (d_hit.max(axis=0) > disp + _OCCLUSION_TOL)
    else:
        occ = np.zeros((h, w), dtype=bool)
    return left_img, right_img, disp.astype(np.float32), occ


def render_scene(scene: Scene, *, occlusion: bool = True) -> ToyPair:
    """Render both views of a scene by ray casting, with the exact left disparity.

    Args:
        scene: The scene description.
        occlusion: Compute the occlusion mask (else it is all False; saves one ray cast per pixel).

    Returns:
        A :class:`ToyPair` of CPU tensors.

    Shape:
        - left, right: (3, H, W)
        - disparity, occlusion: (H, W)
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a Scene, got {type(scene).__name__}")
    left, right, disp, occ = _render_arrays(scene, occlusion)
    return ToyPair(
        torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1))),
        torch.from_numpy(np.ascontiguousarray(right.transpose(2, 0, 1))),
        torch.from_numpy(disp),
        torch.from_numpy(occ),
    )


# ----------------------------------------------------------------------------------------------
# Sampling
# ----------------------------------------------------------------------------------------------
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


def _check_seeds(seeds: int | Sequence[int]) -> Sequence[int]:
    if isinstance(seeds, bool):
        raise TypeError("seeds: expected an int or a sequence of ints, got bool")
    if isinstance(seeds, (int, np.integer)):
        check_number("seeds", int(seeds), minimum=0, integer=True)
        return range(int(seeds))
    if not isinstance(seeds, Sequence) or isinstance(seeds, str):
        raise TypeError(f"seeds: expected an int or a sequence of ints, got {type(seeds).__name__}")
    for i, s in enumerate(seeds):
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"seeds[{i}]: expected a non-negative int, got {s!r}")
    return seeds


class ToyStereoDataset(Dataset[ToyPair]):
    """A map-style dataset of procedural stereo pairs, one per seed (rendered on access).

    Args:
        seeds: The seeds of the items, or an int ``N`` for seeds ``0 .. N-1``.
        config: The scene distribution (default :class:`SceneConfig`).
        occlusion: Compute occlusion masks (else all False).

    Shape:
        - items: :class:`ToyPair` of (3, H, W), (3, H, W), (H, W), (H, W); the default
          ``DataLoader`` collation stacks them to a batch ToyPair with a leading B.
    """

    def __init__(
        self,
        seeds: int | Sequence[int],
        config: SceneConfig | None = None,
        *,
        occlusion: bool = True,
    ) -> None:
        self.seeds = _check_seeds(seeds)
        self.config = SceneConfig() if config is None else config
        if not isinstance(self.config, SceneConfig):
            raise TypeError(f"config: expected a SceneConfig, got {type(self.config).__name__}")
        self.occlusion = bool(occlusion)

    def __len__(self) -> int:
        return len(self.seeds)

    def __getitem__(self, index: int) -> ToyPair:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected 0 <= index < {len(self)}, got {index}")
        return make_pair(int(self.seeds[index]), self.config, occlusion=self.occlusion)


def _save_png(path: str, array: np.ndarray) -> None:
    try:
        from PIL import Image
    except ImportError as e:
        raise ImportError(
            "writing PNG files needs Pillow: pip install 'midas-loss[demo]' (or pip install pillow)"
        ) from e
    Image.fromarray(array).save(path)


def write_toy_dataset(
    root: str | os.PathLike[str],
    seeds: int | Sequence[int],
    config: SceneConfig | None = None,
    *,
    list_name: str = "toy.txt",
    occlusion: bool = True,
    progress: bool = False,
) -> Path:
    """Render pairs and write them to disk as a stereo dataset with a file list.

    Layout under ``root`` (``NNNNNN`` = the zero-padded seed)::

        left/NNNNNN.png    right/NNNNNN.png    (8-bit RGB)
        disp/NNNNNN.pfm    (float32 left disparity, image row order; see midas_loss.io.pfm)
        occ/NNNNNN.png     (8-bit, 255 = occluded; only with occlusion=True)
        <list_name>        (lines "left/NNNNNN.png right/NNNNNN.png disp/NNNNNN.pfm")

    The list is in the format of :func:`midas_loss.io.filelist.read_filelist` (paths relative
    to ``root``), so ``midas-loss generate --root ROOT --list ROOT/<list_name>`` reads it.

    Args:
        root: Output folder (created; existing files are overwritten).
        seeds: Seeds of the pairs, or an int ``N`` for seeds ``0 .. N-1``.
        config: The scene distribution (default :class:`SceneConfig`).
        list_name: File name of the list, written in ``root``.
        occlusion: Also write the occlusion masks.
        progress: Show a tqdm progress bar (if tqdm is installed).

    Returns:
        The path of the file list.
    """
    from ..io.filelist import StereoSample, write_filelist
    from ..io.pfm import write_pfm

    seed_list = _check_seeds(seeds)
    cfg = SceneConfig() if config is None else config
    if not isinstance(cfg, SceneConfig):
        raise TypeError(f"config: expected a SceneConfig, got {type(cfg).__name__}")
    if not isinstance(list_name, str) or not list_name or os.sep in list_name:
        raise ValueError(f"list_name: expected a plain file name, got {list_name!r}")
    out = Path(root)
    subdirs = ["left", "right", "disp"] + (["occ"] if occlusion else [])
    for sub in subdirs:
        (out / sub).mkdir(parents=True, exist_ok=True)
    iterator: Sequence[int] = seed_list
    if progress:
        try:
            from tqdm.auto import tqdm

            iterator = tqdm(seed_list, desc="toy scenes", unit="pair")  # type: ignore[assignment]
        except ImportError:
            pass
    samples: list[StereoSample] = []
    for seed in iterator:
        pair = make_pair(int(seed), cfg, occlusion=occlusion)
        stem = f"{int(seed):06d}"
        for view, img in (("left", pair.left), ("right", pair.right)):
            u8 = (img.permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
            _save_png(str(out / view / f"{stem}.png"), u8)
        write_pfm(out / "disp" / f"{stem}.pfm", pair.disparity.numpy())
        if occlusion:
            _save_png(
                str(out / "occ" / f"{stem}.png"), pair.occlusion.numpy().astype(np.uint8) * 255
            )
        samples.append(StereoSample(f"left/{stem}.png", f"right/{stem}.png", f"disp/{stem}.pfm"))
    list_path = out / list_name
    write_filelist(list_path, samples)
    return list_path
