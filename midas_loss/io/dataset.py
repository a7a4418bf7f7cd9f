"""A training dataset over a file list and a target cache, with student-only augmentation."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..core.checks import check_choice, check_number, check_optional_int
from ..core.slots import pad_slots
from .cache import CACHE_SUFFIX, load_target, read_target_shape
from .crops import random_crop_offset
from .filelist import StereoSample, cache_path_for, read_filelist
from .images import IMAGENET_MEAN, IMAGENET_STD, Normalize, read_disparity, read_image

__all__ = ["StereoTargetDataset", "color_jitter", "occlude_rectangle"]


def _rgb_to_gray(x: Tensor) -> Tensor:
    return (0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2]).unsqueeze(0)


def _shift_hue(x: Tensor, shift: float) -> Tensor:
    """Rotate the hue of an RGB image in [0, 1] by ``shift`` turns (HSV round trip)."""
    r, g, b = x[0], x[1], x[2]
    maxc, _ = x.max(0)
    minc, _ = x.min(0)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    h = torch.where(
        maxc == r,
        ((g - b) / safe) % 6,
        torch.where(maxc == g, (b - r) / safe + 2, (r - g) / safe + 4),
    )
    h = torch.where(delta > 0, h / 6, torch.zeros_like(h))
    s = torch.where(
        maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc)
    )
    v = maxc
    h = (h + shift) % 1.0
    i = torch.floor(h * 6)
    f = h * 6 - i
    p = v * (1 - s)
    q = v * (1 - s * f)
    t = v * (1 - s * (1 - f))
    i = i.long() % 6
    choices = [
        torch.stack((v, t, p)),
        torch.stack((q, v, p)),
        torch.stack((p, v, t)),
        torch.stack((p, q, v)),
        torch.stack((t, p, v)),
        torch.stack((v, p, q)),
    ]
    out = torch.zeros_like(x)
    for k, c in enumerate(choices):
        out = torch.where((i == k).unsqueeze(0), c, out)
    return out


def color_jitter(
    image: Tensor,
    generator: torch.Generator | None = None,
    *,
    brightness: float = 0.4,
    contrast: float = 0.4,
    saturation: float = 0.4,
    hue: float = 0.5 / math.pi,
    gamma: float = 0.2,
) -> Tensor:
    """Random photometric change of one RGB image in [0, 1] (the paper's student augmentation).

    Brightness, contrast and saturation factors are drawn from [1 - a, 1 + a], the hue shift
    from [-hue, hue] (turns), applied in random order (like torchvision's ``ColorJitter``, which
    the authors' release uses with these defaults), then a gamma in [1 - gamma, 1 + gamma].

    Args:
        image: RGB image with values in [0, 1].
        generator: Source of randomness (``None``: torch's global generator).
        brightness: Brightness range.
        contrast: Contrast range.
        saturation: Saturation range.
        hue: Hue range in turns, at most 0.5.
        gamma: Gamma range.

    Returns:
        The jittered image, clamped to [0, 1].

    Shape:
        - image: (3, H, W)
        - output: (3, H, W)
    """
    for name, v in (
        ("brightness", brightness),
        ("contrast", contrast),
        ("saturation", saturation),
        ("gamma", gamma),
    ):
        check_number(name, v, minimum=0.0, maximum=1.0)
    check_number("hue", hue, minimum=0.0, maximum=0.5)
    if image.dim() != 3 or image.shape[0] != 3:
        raise ValueError(f"image: expected an RGB image (3, H, W), got shape {tuple(image.shape)}")

    def u(a: float, centre: float = 1.0) -> float:
        return centre - a + 2 * a * float(torch.rand((), generator=generator))

    x = image.float()
    order = torch.randperm(4, generator=generator).tolist()
    factors = [u(brightness), u(contrast), u(saturation), u(hue, 0.0)]
    for op in order:
        if op == 0:
            x = (x * factors[0]).clamp(0, 1)
        elif op == 1:
            m = _rgb_to_gray(x).mean()
            x = ((x - m) * factors[1] + m).clamp(0, 1)
        elif op == 2:
            g = _rgb_to_gray(x)
            x = ((x - g) * factors[2] + g).clamp(0, 1)
        elif factors[3] != 0:
            x = _shift_hue(x, factors[3])
    x = x.clamp(0, 1) ** u(gamma)
    return x.to(image.dtype)


def occlude_rectangle(
    image: Tensor,
    generator: torch.Generator | None = None,
    *,
    probability: float = 0.5,
    half_height: tuple[float, float] = (35.0, 100.0),
    half_width: tuple[float, float] = (25.0, 75.0),
) -> Tensor:
    """With ``probability``, fill a random rectangle of the image with its mean colour.

    The rectangle's half-sizes are drawn uniformly from ``half_height`` and ``half_width`` (the
    release's ranges for 256×512 crops) and clipped to the image; it is the paper's occlusion
    augmentation of the right image.

    Args:
        image: Image (any value range).
        generator: Source of randomness (``None``: torch's global generator).
        probability: Chance of occluding.
        half_height: Range of half the rectangle's height, rows.
        half_width: Range of half the rectangle's width, columns.

    Returns:
        A new image.

    Shape:
        - image: (C, H, W)
        - output: (C, H, W)
    """
    check_number("probability", probability, minimum=0.0, maximum=1.0)
    if image.dim() != 3:
        raise ValueError(f"image: expected (C, H, W), got shape {tuple(image.shape)}")
    out = image.clone()
    if float(torch.rand((), generator=generator)) >= probability:
        return out
    _, h, w = image.shape
    r = torch.rand(4, generator=generator, dtype=torch.float64).tolist()
    sy = min(int(half_height[0] + r[0] * (half_height[1] - half_height[0])), h // 2)
    sx = min(int(half_width[0] + r[1] * (half_width[1] - half_width[0])), w // 2)
    cy = int(sy + r[2] * (h - 2 * sy))
    cx = int(sx + r[3] * (w - 2 * sx))
    mean = image.float().mean(dim=(1, 2)).to(image.dtype)
    out[:, cy - sy : cy + sy, cx - sx : cx + sx] = mean[:, None, None]
    return out


class StereoTargetDataset(Dataset):
    """(left, right, disp, target) crops from a file list and a target cache.

    The cache file of a sample is its disparity path mirrored under ``cache_dir`` with the
    extension ``.npz`` (what ``midas-loss generate`` writes, and the layout of the authors'
    released cache). One random offset crops all four, so target rows and columns stay those of
    the image; the target is decoded crop-only. Augmentation (``jitter``, ``occlusion``) changes
    only the network input, never ``disp`` or ``target``.

    Args:
        filelist: File list path (``left right disparity`` per line), or a list of samples.
        root: Folder the list's paths are relative to.
        cache_dir: Folder of the target cache.
        crop_size: (rows, columns) of the crops; ``None`` for whole images.
        normalize: ``"imagenet"`` (mean/std, what the upstream networks expect) or ``"unit"``.
        jitter: Colour jitter on both images (independently, like the release).
        occlusion: Occlude a rectangle of the right image with probability 0.5.
        num_slots: Pad targets with empty slots (0, 0, 1) to this K, so images with different
            stored K batch together; a file with more slots is an error. ``None``: as stored.
        seed: With a seed, sample ``i`` in epoch ``e`` (see :meth:`set_epoch`) always gets the
            same crop and augmentation; ``None`` uses torch's global generator (seeded per
            DataLoader worker).

    Shape:
        Each item: left, right (3, h, w) float32; disp (h, w) float32 (invalid pixels as the
        file stores them: non-finite for KITTI PNGs); target (K, 3, h, w) float32.
    """

    def __init__(
        self,
        filelist: str | os.PathLike[str] | Sequence[StereoSample],
        root: str | os.PathLike[str],
        cache_dir: str | os.PathLike[str],
        crop_size: tuple[int, int] | None = (256, 512),
        *,
        normalize: Normalize = "imagenet",
        jitter: bool = False,
        occlusion: bool = False,
        num_slots: int | None = None,
        seed: int | None = None,
    ) -> None:
        check_choice("normalize", normalize, ("imagenet", "unit"))
        self.num_slots = check_optional_int("num_slots", num_slots)
        if seed is not None:
            check_number("seed", seed, integer=True)
        if isinstance(filelist, (str, os.PathLike)):
            samples = read_filelist(filelist, root, require_disparity=True)
        else:
            samples = [StereoSample(s[0], s[1], s[2], os.fspath(root)) for s in filelist]
            for i, s in enumerate(samples):
                if s.disparity is None:
                    raise ValueError(f"filelist[{i}]: expected a disparity path, got None")
        self.samples = samples
        self.cache_dir = os.fspath(cache_dir)
        if crop_size is not None:
            crop_size = (
                int(check_number("crop_size[0]", crop_size[0], minimum=1, integer=True)),
                int(check_number("crop_size[1]", crop_size[1], minimum=1, integer=True)),
            )
        self.crop_size = crop_size
        self.normalize = normalize
        self.jitter = bool(jitter)
        self.occlusion = bool(occlusion)
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch whose crops a seeded dataset yields."""
        self.epoch = int(check_number("epoch", epoch, minimum=0, integer=True))

    def __len__(self) -> int:
        return len(self.samples)

    def cache_path(self, index: int) -> str:
        """The cache file of sample ``index``."""
        return cache_path_for(self.cache_dir, str(self.samples[index].disparity), CACHE_SUFFIX)

    def _to_input(self, image: Tensor) -> Tensor:
        if self.normalize == "imagenet":
            mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
            std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
            image = (image - mean) / std
        return image.contiguous()

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected a value in [0, {len(self)}), got {index}")
        index = index % len(self)
        s = self.samples[index]
        gen = None
        if self.seed is not None:
            gen = torch.Generator().manual_seed(
                (self.seed * 1_000_003 + self.epoch) * 10_000_019 + index
            )
        left_np = read_image(s.resolve("left"))
        right_np = read_image(s.resolve("right"))
        disp_np = read_disparity(s.resolve("disparity"))
        h, w = left_np.shape[:2]
        for name, a in (("right", right_np), ("disparity", disp_np)):
            if a.shape[:2] != (h, w):
                raise ValueError(
                    f"{s.resolve(name)}: expected the left image's size {h}x{w}, got {a.shape[0]}x{a.shape[1]}"
                )
        if self.crop_size is None:
            top, lft, ch, cw = 0, 0, h, w
        else:
            ch, cw = self.crop_size
            top, lft = random_crop_offset(h, w, (ch, cw), gen)
        path = self.cache_path(index)
        shape = read_target_shape(path)
        if shape[-2:] != (h, w):
            raise ValueError(
                f"{path}: expected a target of the image size {h}x{w}, got {shape[2]}x{shape[3]}"
            )
        target = load_target(path, crop=None if self.crop_size is None else (top, lft, ch, cw))
        if self.num_slots is not None:
            k = target.shape[0]
            if k > self.num_slots:
                raise ValueError(f"{path}: has {k} slots, more than num_slots={self.num_slots}")
            target = pad_slots(target, self.num_slots)

        def img(a: np.ndarray) -> Tensor:
            crop = np.ascontiguousarray(a[top : top + ch, lft : lft + cw])
            return torch.from_numpy(crop).permute(2, 0, 1).float().div_(255.0)

        left, right = img(left_np), img(right_np)
        if self.jitter:
            left = color_jitter(left, gen)
            right = color_jitter(right, gen)
        if self.occlusion:
            right = occlude_rectangle(right, gen)
        disp = torch.from_numpy(
            np.ascontiguousarray(disp_np[top : top + ch, lft : lft + cw], dtype=np.float32)
        )
        return self._to_input(left), self._to_input(right), disp, target
