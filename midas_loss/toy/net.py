"""A tiny cost-volume stereo network for the toy pipeline (CPU-trainable in minutes).

The layout follows the upstream networks MIDAS is used with (GwcNet/PSMNet), scaled down:

1. a shared 2-D feature CNN to 1/4 resolution (two stride-2 convolutions, residual blocks);
2. a cost volume over ``ceil(D / 4)`` disparities at 1/4 resolution, either **group-wise
   correlation** (``arch="gwc"``, GwcNet-style: the features are split into ``groups`` groups
   and each group's mean product is one channel) or **concatenation** (``arch="concat"``,
   PSMNet-style: reduced left and shifted right features stacked);
3. a small 3-D hourglass (one stride-2 level) regularising the cost;
4. trilinear upsampling of the 1-channel cost to ``(4 * ceil(D / 4), H, W)`` (cropped to D),
   and a softmax over the D disparity bins.

Like the upstream networks, :meth:`TinyStereoNet.forward` returns the probability volume
(B, D, H, W) in training and in evaluation mode; ``return_logits=True`` also returns the
pre-softmax logits. Bin ``d`` of the volume is disparity ``d`` pixels at the input resolution.

The default width has ~150k parameters (step times: ``benchmarks/toy_table.py``).
"""

from __future__ import annotations

import math
from typing import Literal, overload

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.checks import check_choice, check_image_pair, check_number

__all__ = ["Arch", "InputRange", "TinyStereoNet"]

Arch = Literal["gwc", "concat"]
InputRange = Literal["unit", "imagenet"]

#: Memory format of the 3-D volumes: the CPU convolutions (forward and backward) run faster on
#: channels-last volumes (docs/performance.md, ``benchmarks/toy_net_layers.py``); the values
#: are the same.
_VOLUME_FORMAT = torch.channels_last_3d

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def _conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


def _conv3d_bn(cin: int, cout: int, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class _ResBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = _conv_bn(channels, channels)
        self.conv2 = nn.Sequential(
            nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels)
        )

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.conv2(self.conv1(x)))


class _Features(nn.Module):
    """Shared 2-D feature extractor to 1/4 resolution."""

    def __init__(self, width: int, blocks: int, out_channels: int) -> None:
        super().__init__()
        half = max(width // 2, 1)
        self.body = nn.Sequential(
            _conv_bn(3, half, 2),
            _conv_bn(half, half),
            _conv_bn(half, width, 2),
            *[_ResBlock(width) for _ in range(blocks)],
        )
        self.head = nn.Conv2d(width, out_channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.body(x))


def _shifted_right(right: Tensor, num_disp: int) -> Tensor:
    """Right features at ``x - d`` for d = 0..num_disp-1 (zeros where ``x - d < 0``), as a
    strided view: (B, C, H, W) -> (B, C, num_disp, H, W)."""
    w = right.shape[-1]
    padded = F.pad(right, (num_disp - 1, 0))  # left zero padding
    windows = padded.unfold(3, w, 1)  # (B, C, H, num_disp, W); window k starts at x = k - (nd-1)
    return windows.flip(3).permute(0, 1, 3, 2, 4)  # index d <-> shift d


def _groupwise_correlation(left: Tensor, right: Tensor, num_disp: int, groups: int) -> Tensor:
    """Group-wise correlation volume (GwcNet): (B, C, H, W) x2 -> (B, G, num_disp, H, W),
    ``cost[:, g, d, y, x] = mean_{c in group g} left[:, c, y, x] * right[:, c, y, x - d]``."""
    b, c, h, w = left.shape
    shifted = _shifted_right(right, num_disp)
    prod = left.unsqueeze(2) * shifted  # (B, C, D4, H, W)
    return prod.view(b, groups, c // groups, num_disp, h, w).mean(dim=2)


def _concat_volume(left: Tensor, right: Tensor, num_disp: int) -> Tensor:
    """Concatenation volume (PSMNet): (B, C, H, W) x2 -> (B, 2C, num_disp, H, W); the left
    half is zeroed where ``x - d < 0`` like the right half."""
    shifted = _shifted_right(right, num_disp)
    w = left.shape[-1]
    valid = (
        torch.arange(w, device=left.device)[None, :]
        >= torch.arange(num_disp, device=left.device)[:, None]
    ).to(left.dtype)  # (D4, W)
    lv = left.unsqueeze(2) * valid[None, None, :, None, :]
    return torch.cat([lv, shifted], dim=1)


def _linear_weights(n_out: int, n_in: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """(n_out, n_in) matrix of 1-D linear interpolation with ``align_corners=False`` (the rule
    of ``F.interpolate``: source ``(i + 0.5) * n_in / n_out - 0.5``, clamped at 0, and
    replicated at the far edge)."""
    i = torch.arange(n_out, device=device, dtype=torch.float64)
    src = ((i + 0.5) * (n_in / n_out) - 0.5).clamp(min=0.0)
    i0 = src.floor().long().clamp(max=n_in - 1)
    i1 = (i0 + 1).clamp(max=n_in - 1)
    frac = src - i0
    rows = torch.arange(n_out, device=device)
    a = torch.zeros(n_out, n_in, device=device, dtype=torch.float64)
    a.index_put_((rows, i0), 1.0 - frac, accumulate=True)
    a.index_put_((rows, i1), frac, accumulate=True)
    return a.to(dtype)


def _resize_trilinear(
    x: Tensor, size: tuple[int, int, int], keep: tuple[int, int, int] | None = None
) -> Tensor:
    """``F.interpolate(x, size=size, mode="trilinear", align_corners=False)``, cropped to the
    first ``keep`` (default ``size``) entries of each axis, as three small matrix products.

    Trilinear interpolation is separable, and on CPU the products and their backward are
    several times faster than ``upsample_trilinear3d`` (docs/performance.md); the cropped part
    is never computed, and the result is contiguous.

    Shape:
        - x: (B, C, d, h, w)
        - output: (B, C, *keep)
    """
    d, h, w = x.shape[-3:]
    a_d, a_h, a_w = (
        _linear_weights(n_out, n_in, x.device, x.dtype)[:k]
        for n_out, n_in, k in zip(size, (d, h, w), keep or size, strict=True)
    )
    y = torch.matmul(a_h, x @ a_w.T)  # (B, C, d, H, W)
    b, c, _, hh, ww = y.shape
    return torch.matmul(a_d, y.reshape(b, c, d, hh * ww)).view(b, c, -1, hh, ww)

class TinyStereoNet(nn.Module):
    """Tiny cost-volume stereo network returning probability volumes.

    Args:
        max_disp: Number of disparity bins D (bins 0..D-1 at the input resolution); any D >= 1.
        width: Channels of the 1/4-resolution features (the 3-D part uses ``width // 2``);
            the default 32 gives ~150k parameters.
        groups: Correlation groups (``arch="gwc"``); must divide ``width``.
        arch: ``"gwc"`` (group-wise correlation) or ``"concat"`` (concatenated features).
        blocks: Residual blocks in the feature CNN.
        seed: If given, the parameters are initialised from ``torch.manual_seed(seed)`` inside
            a forked RNG (the global RNG state is left untouched), so equal seeds give equal
            networks.
        input_range: What the images are: ``"unit"`` = RGB in [0, 1] (the toy generator; the
            net normalises with the ImageNet mean/std itself), ``"imagenet"`` = already
            normalised (what :func:`midas_loss.io.images.image_to_tensor` gives by default).
            It only changes the forward pass; the state dict is the same.

    Shape:
        - left, right: (B, 3, H, W), any H, W (padded internally to a multiple of 8, replicate
          at the bottom/right, and cropped back).
        - output: (B, D, H, W) probabilities summing to 1 over D; with ``return_logits=True``
          a pair (probabilities, logits).
    """

    def __init__(
        self,
        max_disp: int,
        width: int = 32,
        groups: int = 8,
        *,
        arch: Arch = "gwc",
        blocks: int = 4,
        seed: int | None = None,
        input_range: InputRange = "unit",
    ) -> None:
        super().__init__()
        check_number("max_disp", max_disp, minimum=1, integer=True)
        check_number("width", width, minimum=2, integer=True)
        check_number("groups", groups, minimum=1, integer=True)
        check_number("blocks", blocks, minimum=0, integer=True)
        check_choice("arch", arch, ("gwc", "concat"))
        check_choice("input_range", input_range, ("unit", "imagenet"))
        if arch == "gwc" and width % groups != 0:
            raise ValueError(f"groups: expected a divisor of width={width}, got {groups}")
        if seed is not None:
            check_number("seed", seed, minimum=0, integer=True)
        self.max_disp = int(max_disp)
        self.width = int(width)
        self.groups = int(groups)
        self.arch: Arch = arch
        self.input_range: InputRange = input_range
        self.seed = seed
        self.num_disp4 = math.ceil(self.max_disp / 4)
        c3 = max(self.width // 2, 1)

        with torch.random.fork_rng(devices=[], enabled=seed is not None):
            if seed is not None:
                torch.manual_seed(seed)
            if arch == "gwc":
                self.features = _Features(self.width, blocks, self.width)
                cost_channels = self.groups
            else:
                reduced = max(self.width // 4, 1)
                self.features = _Features(self.width, blocks, reduced)
                cost_channels = 2 * reduced
            self.pre = nn.Sequential(_conv3d_bn(cost_channels, c3), _conv3d_bn(c3, c3))
            self.down = nn.Sequential(_conv3d_bn(c3, 2 * c3, stride=2), _conv3d_bn(2 * c3, 2 * c3))
            self.up = _conv3d_bn(2 * c3, c3, relu=False)
            self.post = _conv3d_bn(c3, c3)
            self.classify = nn.Conv3d(c3, 1, 3, 1, 1)

        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def extra_repr(self) -> str:
        return f"max_disp={self.max_disp}, width={self.width}, groups={self.groups}, arch={self.arch!r}"

    def _cost(self, fl: Tensor, fr: Tensor) -> Tensor:
        if self.arch == "gwc":
            return _groupwise_correlation(fl, fr, self.num_disp4, self.groups)
        return _concat_volume(fl, fr, self.num_disp4)

    @overload
    def forward(
        self, left: Tensor, right: Tensor, return_logits: Literal[False] = ...
    ) -> Tensor: ...

    @overload
    def forward(
        self, left: Tensor, right: Tensor, return_logits: Literal[True]
    ) -> tuple[Tensor, Tensor]: ...

    def forward(
        self, left: Tensor, right: Tensor, return_logits: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Probability volume of the left view.

        Args:
            left: Left images.
            right: Right images.
            return_logits: Also return the pre-softmax logits.

        Returns:
            Probabilities (B, D, H, W) (softmax computed in float32 or wider, returned in
            the input dtype), or ``(probabilities, logits)``.

        Shape:
            - left, right: (B, 3, H, W)
            - output: (B, D, H, W)
        """
        check_image_pair(left, right)
        b, _, h, w = left.shape
        x = torch.cat([left, right], dim=0)
        if self.input_range == "unit":
            x = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        ph, pw = (-h) % 8, (-w) % 8
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        feats = self.features(x)
        fl, fr = feats[:b], feats[b:]
        cost = self._cost(fl, fr).contiguous(memory_format=_VOLUME_FORMAT)
        pre = self.pre(cost)
        down = self.down(pre)
        up = _resize_trilinear(down, pre.shape[-3:])
        y = F.relu(pre + self.up(up))
        y = self.classify(self.post(y))  # (B, 1, D4, H/4, W/4)
        d4, h4, w4 = y.shape[-3:]
        logits = _resize_trilinear(y, (4 * d4, 4 * h4, 4 * w4), (self.max_disp, h, w))[:, 0]
        acc = torch.promote_types(logits.dtype, torch.float32)
        prob = torch.softmax(logits.to(acc), dim=1).to(logits.dtype)
        if return_logits:
            return prob, logits
        return prob
