"""Procedural stereo scenes with exact disparity: the scene description (plain data).

A scene is a background plane, optionally a ground plane, and a few occluding objects
(rectangles, ellipses, star-shaped polygons), each on its own slanted plane and painted with a
texture (see :mod:`midas_loss.toy.textures`). Everything is described in the left camera's
pixel coordinates: a surface is the set of left-image points ``(x, y)`` inside its shape, its
disparity is the plane ``d(x, y) = a x + b y + c``, and its texture is a fixed affine map of
``(x, y)``. The right view sees the point ``(x, y)`` at ``x_right = x - d(x, y)`` (same row).

Modules: this one holds the description (:class:`Scene` and its parts), the distribution of
random scenes (:class:`SceneConfig`) and a rendered pair (:class:`ToyPair`);
:mod:`~midas_loss.toy.rendering` ray-casts a scene, :mod:`~midas_loss.toy.sampling` draws random
scenes from a seed and :mod:`~midas_loss.toy.scenes` serves them as a ``Dataset`` and writes
them to disk. The description is plain data, so tests can re-render it by other means.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

from torch import Tensor

from ..core.checks import check_choice, check_number
from .textures import DEFAULT_TEXTURES, _validate_names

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
]

ShapeKind = Literal["full", "rectangle", "ellipse", "polygon"]
_OBJECT_SHAPES: tuple[str, ...] = ("rectangle", "ellipse", "polygon")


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
