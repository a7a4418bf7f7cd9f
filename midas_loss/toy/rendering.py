"""Rendering of a toy scene (:class:`~midas_loss.toy.geometry.Scene`) by ray casting.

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
independently in each view.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from .geometry import Photometric, Scene, Shape, Surface, ToyPair
from .textures import load_texture, sample_texture

__all__ = ["render_scene"]

_OCCLUSION_TOL = 1e-6  # px; planes in float64, so exact up to rounding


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
