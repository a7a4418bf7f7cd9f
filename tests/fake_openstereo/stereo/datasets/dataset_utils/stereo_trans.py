import random

import numpy as np
import torch


class Compose:
    def __init__(self, transforms):
        self.transforms = transforms

    def __call__(self, sample):
        for t in self.transforms:
            sample = t(sample)
        return sample


class TransposeImage:
    def __init__(self, config):
        self.config = config

    def __call__(self, sample):
        sample["left"] = sample["left"].transpose((2, 0, 1))
        sample["right"] = sample["right"].transpose((2, 0, 1))
        return sample


class ToTensor:
    def __init__(self, config):
        self.config = config

    def __call__(self, sample):
        for k in sample.keys():
            if isinstance(sample[k], np.ndarray):
                sample[k] = torch.from_numpy(sample[k].copy()).to(torch.float32)
        return sample


class NormalizeImage:
    def __init__(self, config):
        self.mean = torch.tensor(config.MEAN).view(3, 1, 1)
        self.std = torch.tensor(config.STD).view(3, 1, 1)

    def __call__(self, sample):
        for k in ("left", "right"):
            sample[k] = (sample[k] / 255.0 - self.mean) / self.std
        return sample


class RandomCrop:
    """Crops every array under the same offsets (the right image may jitter in y)."""

    def __init__(self, config):
        self.crop_size = config.SIZE
        self.y_jitter = config.get("Y_JITTER", False)

    def __call__(self, sample):
        ch, cw = self.crop_size
        height, width = sample["left"].shape[:2]
        if cw > width or ch > height:
            return sample
        n = 2 if (self.y_jitter and np.random.rand() < 0.5) else 0  # noqa: NPY002  (global RNG, as upstream)
        y1 = random.randint(n, height - ch - n)
        x1 = random.randint(0, width - cw)
        y2 = y1 + np.random.randint(-n, n + 1)  # noqa: NPY002
        for k in sample.keys():
            y = y2 if k == "right" else y1
            sample[k] = sample[k][y : y + ch, x1 : x1 + cw]
        return sample


class RandomFlip:
    """Flips the named keys only."""

    def __init__(self, config):
        self.prob = config.PROB

    def __call__(self, sample):
        if np.random.rand() < self.prob:  # noqa: NPY002
            for k in ("left", "right", "disp"):
                sample[k] = np.ascontiguousarray(sample[k][::-1])
        return sample


class RightTopPad:
    """Pads the named keys only."""

    def __init__(self, config):
        self.size = config.SIZE

    def __call__(self, sample):
        h, w = sample["left"].shape[:2]
        th, tw = self.size
        for k in ("left", "right"):
            sample[k] = np.pad(sample[k], ((th - h, 0), (0, tw - w), (0, 0)), "edge")
        sample["disp"] = np.pad(sample["disp"], ((th - h, 0), (0, tw - w)), "constant")
        return sample


class StereoColorJitter:
    """Photometric: one brightness factor per sample (global numpy RNG), both images."""

    def __init__(self, config):
        self.brightness = list(config.BRIGHTNESS)

    def __call__(self, sample):
        f = np.random.uniform(*self.brightness)  # noqa: NPY002
        for k in ("left", "right"):
            sample[k] = sample[k] * f
        return sample


class RandomErase:
    """Photometric: a rectangle of the right image set to its mean colour, in place."""

    def __init__(self, config):
        self.prob = config.PROB

    def __call__(self, sample):
        img = sample["right"]
        if np.random.rand() < self.prob:  # noqa: NPY002
            h, w = img.shape[:2]
            y, x = np.random.randint(0, h // 2), np.random.randint(0, w // 2)  # noqa: NPY002
            img[y : y + h // 4, x : x + w // 4, :] = img.reshape(-1, 3).mean(0)
        return sample
