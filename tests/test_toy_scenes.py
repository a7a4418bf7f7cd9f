"""Tests of the procedural stereo scenes (midas_loss.toy: geometry, rendering, sampling, scenes).

Geometry is checked against a per-pixel reference written here from the description in the
module docstring (plain Python loops, independent point-in-shape tests; polygons by the
winding number), and against exact hand-computed pixels of a fronto-parallel scene.
Scenes that need no scikit-image use the procedural textures only.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from midas_loss.toy import (
    Photometric,
    Plane,
    Scene,
    SceneConfig,
    Shape,
    Surface,
    SurfaceTexture,
    ToyStereoDataset,
    make_pair,
    render_scene,
    sample_scene,
    write_toy_dataset,
)
from midas_loss.toy.textures import PROCEDURAL_TEXTURES

SMALL = SceneConfig(height=24, width=40, disp_range=(1.0, 14.0), textures=PROCEDURAL_TEXTURES)


# ----------------------------------------------------------------------------------------------
# Reference (per pixel)
# ----------------------------------------------------------------------------------------------
def _ref_inside(shape: Shape, x: float, y: float) -> bool:
    if shape.kind == "full":
        return True
    if shape.kind == "polygon":
        # winding number (sum of the signed angles the edges subtend), a different algorithm
        # from the package's even-odd crossing test; star-shaped polygons are simple, so the
        # two rules agree
        total = 0.0
        verts = shape.vertices
        for (x0, y0), (x1, y1) in zip(verts, verts[1:] + verts[:1], strict=True):
            a0 = math.atan2(y0 - y, x0 - x)
            a1 = math.atan2(y1 - y, x1 - x)
            total += (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
        return abs(total) > math.pi
    # rotate the offset by -angle into the shape's own frame
    dx, dy = x - shape.center[0], y - shape.center[1]
    c, s = math.cos(-shape.angle), math.sin(-shape.angle)
    u, v = c * dx - s * dy, s * dx + c * dy
    u, v = u / shape.radii[0], v / shape.radii[1]
    if shape.kind == "ellipse":
        return u * u + v * v <= 1.0
    return abs(u) <= 1.0 and abs(v) <= 1.0


def _ref_left(scene: Scene, x: float, y: float) -> tuple[int, float]:
    best, best_d = -1, -math.inf
    for i, s in enumerate(scene.surfaces):
        d = s.plane.a * x + s.plane.b * y + s.plane.c
        if _ref_inside(s.shape, x, y) and d > best_d:
            best, best_d = i, d
    return best, best_d


def _ref_right(scene: Scene, xr: float, y: float) -> tuple[int, float]:
    """Walk along the right ray: the surface point (x, y) with x - d(x, y) = xr."""
    best, best_d = -1, -math.inf
    for i, s in enumerate(scene.surfaces):
        a, b, c = s.plane.a, s.plane.b, s.plane.c
        x = (xr + b * y + c) / (1.0 - a)
        d = a * x + b * y + c
        assert abs(x - d - xr) < 1e-9
        if _ref_inside(s.shape, x, y) and d > best_d:
            best, best_d = i, d
    return best, best_d


def _flat_colour_scene(scene: Scene) -> tuple[Scene, np.ndarray]:
    """The same geometry with each surface painted a distinct flat colour (contrast 0)."""
    rng = np.random.default_rng(0)
    tints = rng.uniform(0.2, 1.0, size=(len(scene.surfaces), 3))
    surfaces = tuple(
        Surface(s.plane, s.shape, SurfaceTexture("noise", contrast=0.0, tint=tuple(map(float, t))))
        for s, t in zip(scene.surfaces, tints, strict=True)
    )
    from midas_loss.toy.textures import load_texture

    mean = load_texture("noise").mean(axis=(0, 1))
    return Scene(scene.height, scene.width, surfaces), tints * mean


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_matches_per_pixel_reference(seed: int) -> None:
    cfg = SceneConfig(
        height=12,
        width=32,
        disp_range=(1.0, 14.0),
        num_objects=(3, 5),
        ground_prob=0.5,
        textures=PROCEDURAL_TEXTURES,
        photometric=False,
    )
    scene, colours = _flat_colour_scene(sample_scene(seed, cfg))
    pair = render_scene(scene)
    h, w = cfg.height, cfg.width
    for y in range(h):
        for x in range(w):
            i, d = _ref_left(scene, float(x), float(y))
            assert pair.disparity[y, x].item() == pytest.approx(d, abs=1e-4)
            np.testing.assert_allclose(pair.left[:, y, x].numpy(), colours[i], atol=1e-5)
            j, _ = _ref_right(scene, float(x), float(y))
            np.testing.assert_allclose(pair.right[:, y, x].numpy(), colours[j], atol=1e-5)
            # occluded: out of the right image, or a closer surface on the right ray at x - d
            xr = x - d
            k, dk = _ref_right(scene, xr, float(y))
            occluded = xr < 0 or dk > d + 1e-6
            assert bool(pair.occlusion[y, x]) == occluded, (seed, y, x)
            if not occluded:
                assert k == i


def _fronto_scene(photometric: bool = False) -> Scene:
    bg = Surface(Plane(0.0, 0.0, 5.0), Shape("full"), SurfaceTexture("noise", scale=1.0))
    box = Surface(
        Plane(0.0, 0.0, 12.0),
        Shape("rectangle", center=(35.0, 10.0), radii=(5.0, 4.0)),
        SurfaceTexture("stripes", origin=(3.0, 7.0), scale=1.3),
    )
    p = Photometric(gain=(1.1, 0.9, 1.0), bias=0.02, gamma=0.9, noise_std=0.01, noise_seed=3)
    return Scene(20, 48, (bg, box), p if photometric else None, p if photometric else None)


def test_fronto_parallel_exact_geometry() -> None:
    pair = render_scene(_fronto_scene())
    left, right, disp, occ = pair
    # disparity: 12 on the box (x 30..40, y 6..14), 5 elsewhere
    inside = torch.zeros(20, 48, dtype=torch.bool)
    inside[6:15, 30:41] = True
    assert torch.equal(disp, torch.where(inside, 12.0, 5.0))
    # right view = left shifted by d where visible (bitwise: same texture lookups)
    for y, x in [(0, 5), (3, 20), (19, 47), (10, 22), (10, 41)]:  # background
        assert not occ[y, x]
        assert torch.equal(right[:, y, x - 5], left[:, y, x])
    for y, x in [(6, 30), (10, 35), (14, 40)]:  # box corners and centre
        assert not occ[y, x]
        assert torch.equal(right[:, y, x - 12], left[:, y, x])
    # occlusion: x < 5 (out of frame), and the background strip x in [23, 30) on the box rows,
    # whose match x - 5 in [18, 25) is covered by the box's right image at [18, 28]
    expected = torch.zeros(20, 48, dtype=torch.bool)
    expected[:, :5] = True
    expected[6:15, 23:30] = True
    assert torch.equal(occ, expected)
    # the right view shows the box at [18, 28]
    for y in (6, 10, 14):
        for xr in (18, 23, 28):
            assert torch.equal(right[:, y, xr], left[:, y, xr + 12])


def test_visible_pixels_agree_with_right_view_all_scenes() -> None:
    """For every unoccluded left pixel with an integer match position, right[x - d] == left[x]
    when photometric changes are off (same surface point, same texture lookup)."""
    cfg = SceneConfig(
        height=24,
        width=48,
        disp_range=(2.0, 20.0),
        textures=PROCEDURAL_TEXTURES,
        photometric=False,
        max_slant=0.0,
    )
    checked = 0
    for seed in range(6):
        scene = sample_scene(seed, cfg)
        # snap planes to integer fronto-parallel disparities
        snapped = tuple(
            Surface(Plane(0.0, 0.0, float(round(s.plane.c))), s.shape, s.texture)
            for s in scene.surfaces
        )
        left, right, disp, occ = render_scene(Scene(scene.height, scene.width, snapped))
        ys, xs = torch.nonzero(~occ, as_tuple=True)
        xr = xs - disp[ys, xs].long()
        torch.testing.assert_close(right[:, ys, xr], left[:, ys, xs], rtol=0, atol=1e-6)
        checked += ys.numel()
    assert checked > 1000


def test_determinism_and_seed_dependence() -> None:
    a = make_pair(7, SMALL)
    b = make_pair(7, SMALL)
    c = make_pair(8, SMALL)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert not torch.equal(a.disparity, c.disparity)
    g = make_pair(np.random.default_rng(7), SMALL)
    assert torch.equal(g.left, a.left)
    assert sample_scene(7, SMALL) == sample_scene(7, SMALL)


def test_value_ranges_and_dtypes() -> None:
    cfg = SceneConfig(
        height=24,
        width=40,
        disp_range=(3.0, 14.0),
        textures=PROCEDURAL_TEXTURES,
        gain=(0.2, 3.0),
        bias=(-0.3, 0.3),
        noise_std=(0.0, 0.2),
    )
    for seed in range(5):
        left, right, disp, occ = make_pair(seed, cfg)
        assert left.shape == right.shape == (3, 24, 40)
        assert disp.shape == occ.shape == (24, 40)
        assert left.dtype == right.dtype == disp.dtype == torch.float32
        assert occ.dtype == torch.bool
        for img in (left, right):
            assert img.min() >= 0 and img.max() <= 1
        assert torch.isfinite(disp).all()
        assert disp.min() >= 3.0 - 1e-4 and disp.max() <= 14.0 + 1e-4


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), lo=st.floats(0.5, 10.0), span=st.floats(1.0, 30.0))
def test_property_disparity_range_and_left_border(seed: int, lo: float, span: float) -> None:
    cfg = SceneConfig(height=12, width=48, disp_range=(lo, lo + span), textures=PROCEDURAL_TEXTURES)
    pair = make_pair(seed, cfg)
    d = pair.disparity
    assert torch.isfinite(d).all()
    assert d.min() >= lo - 1e-3 and d.max() <= lo + span + 1e-3
    xs = torch.arange(48, dtype=torch.float32).expand(12, 48)
    # matches left of the right image are always occluded
    assert pair.occlusion[(xs - d) < 0].all()


def test_photometric_changes_are_per_view() -> None:
    plain = render_scene(_fronto_scene(False))
    changed = render_scene(_fronto_scene(True))
    assert torch.equal(plain.disparity, changed.disparity)
    assert torch.equal(plain.occlusion, changed.occlusion)
    assert not torch.allclose(plain.left, changed.left, atol=1e-3)
    # the rule of Photometric: clip(gain * I ** gamma + bias + noise)
    p = _fronto_scene(True).left_photometric
    assert p is not None
    base = plain.left.permute(1, 2, 0).numpy()
    noise = np.random.default_rng(p.noise_seed).standard_normal(base.shape, dtype=np.float32)
    expected = np.clip(np.asarray(p.gain) * base**p.gamma + p.bias + p.noise_std * noise, 0, 1)
    np.testing.assert_allclose(changed.left.permute(1, 2, 0).numpy(), expected, atol=1e-5)
    # independent noise per view when the seeds differ
    cfg = SceneConfig(height=16, width=32, textures=PROCEDURAL_TEXTURES, noise_std=(0.05, 0.05))
    s = sample_scene(3, cfg)
    assert s.left_photometric != s.right_photometric


def test_dataset_and_collate() -> None:
    ds = ToyStereoDataset(range(10, 14), SMALL)
    assert len(ds) == 4
    item = ds[1]
    assert torch.equal(item.disparity, make_pair(11, SMALL).disparity)
    assert torch.equal(ds[-1].left, ds[3].left)
    with pytest.raises(IndexError, match="index"):
        ds[4]
    loader = torch.utils.data.DataLoader(ds, batch_size=2)
    batch = next(iter(loader))
    assert batch.left.shape == (2, 3, 24, 40)
    assert batch.disparity.shape == (2, 24, 40)
    assert batch.occlusion.dtype == torch.bool
    assert len(ToyStereoDataset(3, SMALL)) == 3
    no_occ = ToyStereoDataset([5], SMALL, occlusion=False)[0]
    assert not no_occ.occlusion.any()


def test_write_toy_dataset_roundtrip(tmp_path) -> None:
    pytest.importorskip("PIL")
    from PIL import Image

    from midas_loss.io.filelist import read_filelist
    from midas_loss.io.pfm import read_pfm

    list_path = write_toy_dataset(tmp_path / "toy", [4, 9], SMALL, list_name="train.txt")
    assert list_path == tmp_path / "toy" / "train.txt"
    samples = read_filelist(list_path, tmp_path / "toy", require_disparity=True)
    assert [s.left for s in samples] == ["left/000004.png", "left/000009.png"]
    for s, seed in zip(samples, [4, 9], strict=True):
        pair = make_pair(seed, SMALL)
        disp = read_pfm(s.resolve("disparity"))
        np.testing.assert_array_equal(disp, pair.disparity.numpy())
        left = np.asarray(Image.open(s.resolve("left")).convert("RGB"), dtype=np.float32) / 255
        np.testing.assert_allclose(left, pair.left.permute(1, 2, 0).numpy(), atol=0.5 / 255 + 1e-6)
        occ = np.asarray(Image.open(tmp_path / "toy" / "occ" / f"{seed:06d}.png"))
        np.testing.assert_array_equal(occ > 127, pair.occlusion.numpy())


def test_validation_messages() -> None:
    with pytest.raises(ValueError, match="disp_range: expected low < high"):
        SceneConfig(disp_range=(5.0, 5.0))
    with pytest.raises(ValueError, match=r"disp_range\[0\]: expected a value >= 0"):
        SceneConfig(disp_range=(-1.0, 5.0))
    with pytest.raises(ValueError, match=r"textures\[1\]: expected one of"):
        SceneConfig(textures=("noise", "nope"))
    with pytest.raises(ValueError, match=r"shapes\[0\]: expected one of"):
        SceneConfig(shapes=("triangle",))
    with pytest.raises(ValueError, match="num_objects: expected min <= max"):
        SceneConfig(num_objects=(3, 2))
    with pytest.raises(ValueError, match="height: expected a value >= 4"):
        SceneConfig(height=2)
    with pytest.raises(ValueError, match=r"max_slant: expected a value <= 0\.5"):
        SceneConfig(max_slant=0.9)
    with pytest.raises(ValueError, match=r"Plane\.a: expected \|a\| < 1"):
        Plane(1.0, 0.0, 3.0)
    with pytest.raises(ValueError, match=r"Shape\.vertices: expected at least 3"):
        Shape("polygon", vertices=((0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(ValueError, match=r"Scene\.surfaces: expected a surface of kind \'full\'"):
        Scene(
            8,
            8,
            (
                Surface(
                    Plane(0, 0, 1),
                    Shape("ellipse", (2.0, 2.0), (1.0, 1.0)),
                    SurfaceTexture("noise"),
                ),
            ),
        )
    with pytest.raises(ValueError, match="seed: expected a non-negative int"):
        make_pair(-1, SMALL)
    with pytest.raises(TypeError, match="seed: expected a non-negative int or a numpy Generator"):
        make_pair(1.5, SMALL)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="config: expected a SceneConfig"):
        sample_scene(0, {"height": 8})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"seeds\[1\]: expected a non-negative int"):
        ToyStereoDataset([1, -2])
    with pytest.raises(TypeError, match="scene: expected a Scene"):
        render_scene("scene")  # type: ignore[arg-type]


def test_default_config_uses_skimage_textures() -> None:
    pytest.importorskip("skimage")
    pair = make_pair(0)
    assert pair.left.shape == (3, 64, 128)
    scene = sample_scene(0)
    names = {s.texture.name for seed in range(20) for s in sample_scene(seed).surfaces}
    assert len(names) > 5
    assert scene.surfaces[0].shape.kind == "full"
