"""MIDAS targets built during training, without a cache: :class:`OnlineTarget`.

The offline path runs every member over every full image once and caches the target, which
forbids augmentations that move pixels. :class:`OnlineTarget` builds the target in the training
step instead, from the batch the student sees after the geometric augmentation (crop, scale,
flip) and before the student-only photometric one (colour jitter, occlusion): the frozen
members run in eval mode under ``torch.inference_mode()`` (optionally under autocast) and the
target (:class:`~midas_loss.target.MidasTarget`) is built on the same device.

Windows. A member run on the crop alone misses what lies outside it: worst are left-image
pixels whose match in the right image falls left of the crop. Given the uncropped images and
each sample's crop, the members run on a *window* around the crop: wider to the left by the
disparity range (D pixels), by ``margin`` pixels on the other sides (and to the left beyond
the disparity range), clipped to the image; the volumes are then cropped back to the crop. The
running itself is generation's (:func:`midas_loss.offline.stages.run_members`: pad to
``pad_to``, run, crop back), so on full images the online target equals the one generation
builds, bit for bit (same back-end and dtype).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .core.checks import check_choice, check_number
from .core.slots import pad_slots
from .family import target_kind, uses_members
from .offline.inference import PRECISIONS, Precision, autocast_dtype
from .offline.stages import run_members
from .target import MidasTarget

__all__ = ["OnlineTarget", "crop_window"]


def crop_window(
    crop: tuple[int, int, int, int], image_size: tuple[int, int], num_bins: int, margin: int
) -> tuple[int, int, int, int]:
    """The window the members run on for one crop: ``(top, left, bottom, right)``, exclusive
    ends, in image pixels.

    Args:
        crop: ``(y0, x0, h, w)``: the crop's top-left corner and size.
        image_size: ``(H, W)`` of the uncropped image.
        num_bins: The members' disparity range D (pixels at the image's resolution).
        margin: Receptive-field margin in pixels, on every side (and beyond D on the left).

    Returns:
        The window, clipped to the image.
    """
    y0, x0, h, w = crop
    height, width = image_size
    return max(0, y0 - margin), max(0, x0 - num_bins - margin), min(height, y0 + h + margin), min(width, x0 + w + margin)


class OnlineTarget(nn.Module):
    """MIDAS target parameters from frozen ensemble members, built in the training step.

    Args:
        members: The pre-trained members; each is called as ``member(left, right)`` and returns
            a probability volume (B, D, H, W) (or a sequence whose last entry is one). They are
            frozen here: eval mode, no gradients. May be empty when ``target`` reads no volume
            (:class:`~midas_loss.ADLTarget`); then no member runs.
        num_bins: The student's D; a member whose D differs is refused.
        target: Any member of the target family (:mod:`midas_loss.family`): default
            ``MidasTarget()`` (the paper preset); :class:`~midas_loss.ADLTarget` (built from the
            crop's label, as ADL's release does, members not run); or a dense
            :class:`~midas_loss.DistillationTarget` (the way to train the distillation baselines
            at scale: a dense target is 0.4 GB per SceneFlow image, too large to cache).
        margin: Receptive-field margin of the window around a crop, in pixels.
        pad_to: Padding multiple of the members' input (as generation's ``--pad-to``).
        precision: The members' autocast: ``"fp32"`` (none), ``"bf16"`` or ``"fp16"``.
        target_batch_size: How many samples' member volumes are held at once before their
            target is built (None: the whole batch, one target call). The volumes take
            B x M x D x h x w floats; 1 holds one sample's, at the cost of one target call per
            sample. The parameters are the same either way (padded to one K).

    Shape:
        - left, right: (B, 3, H, W), the images before the student-only photometric
          augmentation; uncropped when ``crops`` is given. Or B pairs of (3, H_i, W_i) in two
          sequences, when the uncropped images differ in size (data sets of mixed sizes, or
          windows a data pipeline cut already)
        - disp: (B, h, w), the label of what the student sees
        - crops: B x (y0, x0, h, w), each in its own image, or ``None`` (the images are what
          the student sees)
        - output: (B, K, 3, h, w) for a parameter target, ready for
          :class:`~midas_loss.MixtureLaplacianCE`; (B, D, h, w) for a dense one, ready for
          :class:`~midas_loss.DistributionCE` (:func:`~midas_loss.loss_for_target` picks it)

    Example:
        >>> class Member(nn.Module):
        ...     def forward(self, left, right):
        ...         return torch.softmax(torch.zeros(left.shape[0], 24, *left.shape[2:]), 1)
        >>> online = OnlineTarget([Member(), Member()], num_bins=24, pad_to=1)
        >>> params = online(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8), torch.full((1, 8, 8), 5.0))
        >>> params.shape[2:]
        torch.Size([3, 8, 8])
    """

    def __init__(
        self,
        members: Sequence[nn.Module],
        *,
        num_bins: int,
        target: nn.Module | None = None,
        margin: int = 16,
        pad_to: int = 32,
        precision: Precision = "fp32",
        target_batch_size: int | None = None,
    ) -> None:
        super().__init__()
        target = target if target is not None else MidasTarget()
        needs_members = uses_members(target)
        target_kind(target)  # a family member
        if isinstance(members, nn.Module) or not isinstance(members, Sequence):
            raise TypeError(f"members: expected a non-empty sequence of modules, got {type(members).__name__}")
        if needs_members and not members:
            raise TypeError(
                f"members: expected a non-empty sequence of modules (the target {type(target).__name__} reads "
                "their volumes), got an empty one"
            )
        for i, m in enumerate(members):
            if not isinstance(m, nn.Module):
                raise TypeError(f"members[{i}]: expected an nn.Module, got {type(m).__name__}")
        self.num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        self.margin = int(check_number("margin", margin, minimum=0, integer=True))
        self.pad_to = int(check_number("pad_to", pad_to, minimum=1, integer=True))
        check_choice("precision", precision, PRECISIONS)
        self.target_batch_size = (
            None if target_batch_size is None
            else int(check_number("target_batch_size", target_batch_size, minimum=1, integer=True))
        )
        self.precision: Precision = precision
        self.members = nn.ModuleList(members)
        self.members.requires_grad_(False)
        self.target = target
        self.needs_members = needs_members

    def train(self, mode: bool = True) -> OnlineTarget:
        """The members stay in eval mode whatever the mode of the module around them."""
        super().train(mode)
        self.members.eval()
        return self

    def forward(
        self,
        left: Tensor | Sequence[Tensor],
        right: Tensor | Sequence[Tensor],
        disp: Tensor,
        crops: Sequence[tuple[int, int, int, int]] | None = None,
    ) -> Tensor:
        """Target parameters for the batch; see the class docstring for the shapes."""
        self.members.eval()
        pairs = _image_pairs(left, right)
        b = len(pairs)
        if crops is None:
            sizes = {tuple(lf.shape[1:]) for lf, _ in pairs}
            if len(sizes) != 1:
                raise ValueError(
                    f"crops: expected crops when the images differ in size, got None for sizes {sorted(sizes)}"
                )
            crops = [(0, 0, int(lf.shape[1]), int(lf.shape[2])) for lf, _ in pairs]
        if len(crops) != b:
            raise ValueError(f"crops: expected {b} crops (one per sample), got {len(crops)}")
        sizes = {(int(c[2]), int(c[3])) for c in crops}
        if len(sizes) != 1:
            raise ValueError(f"crops: expected one crop size for the batch, got {sorted(sizes)}")
        (h, w), = sizes
        if disp.shape != (b, h, w):
            raise ValueError(f"disp: expected shape {(b, h, w)} (B and the crop size), got {tuple(disp.shape)}")
        if not self.needs_members:
            for i, ((lf, _), crop) in enumerate(zip(pairs, crops, strict=True)):
                _check_crop(i, crop, (h, w), (int(lf.shape[1]), int(lf.shape[2])))
            with torch.inference_mode():
                out = self.target(None, disp.to(pairs[0][0].device, torch.float32), num_bins=self.num_bins)
            return out.clone()
        vols: list[list[Tensor]] = []
        done: list[Tensor] = []
        cast = autocast_dtype(self.precision)
        per_call = self.target_batch_size or b
        for i, ((lf, rt), crop) in enumerate(zip(pairs, crops, strict=True)):
            y0, x0 = int(crop[0]), int(crop[1])
            height, width = int(lf.shape[1]), int(lf.shape[2])
            _check_crop(i, crop, (h, w), (height, width))
            top, lft, bot, rgt = crop_window((y0, x0, h, w), (height, width), self.num_bins, self.margin)
            v, d = run_members(
                list(self.members), lf[:, top:bot, lft:rgt], rt[:, top:bot, lft:rgt], lf.device, self.pad_to, cast,
            )
            if d != self.num_bins:
                raise ValueError(f"members: expected D = {self.num_bins} bins (the student's), got {d}")
            vols.append([x[:, :, y0 - top : y0 - top + h, x0 - lft : x0 - lft + w] for x in v])
            if len(vols) == per_call or i == b - 1:
                done.append(self._target(vols, disp[i + 1 - len(vols) : i + 1]))
                vols = []
        if len(done) == 1:
            out = done[0]
        elif done[0].dim() == 4:  # dense targets: one D
            out = torch.cat(done)
        else:
            k = max(int(p.shape[1]) for p in done)
            out = torch.cat([pad_slots(p, k) for p in done])
        return out.clone()  # a normal tensor, usable in autograd as a constant

    def _target(self, vols: list[list[Tensor]], disp: Tensor) -> Tensor:
        """The target of consecutive samples from their members' volumes (M per sample)."""
        batch = [torch.cat([s[k] for s in vols]).contiguous() for k in range(len(self.members))]
        with torch.inference_mode():
            return self.target(batch, disp.to(batch[0].device, torch.float32))


def _check_crop(i: int, crop: Sequence[int], size: tuple[int, int], image: tuple[int, int]) -> None:
    """Crop ``i`` lies inside its (H, W) image."""
    y0, x0 = int(crop[0]), int(crop[1])
    if y0 < 0 or x0 < 0 or y0 + size[0] > image[0] or x0 + size[1] > image[1]:
        raise ValueError(f"crops[{i}]: expected a crop inside the {image[0]}x{image[1]} image, got {tuple(crop)}")


def _image_pairs(left: Tensor | Sequence[Tensor], right: Tensor | Sequence[Tensor]) -> list[tuple[Tensor, Tensor]]:
    """The batch's (3, H_i, W_i) image pairs, from two (B, 3, H, W) batches or two sequences.

    Raises:
        ValueError: Batches of different shapes, sequences of different lengths, or a pair
            whose images are not two (3, H, W) images of one shape.
    """
    if isinstance(left, Tensor) or isinstance(right, Tensor):
        if not (isinstance(left, Tensor) and isinstance(right, Tensor)) or left.dim() != 4 or right.shape != left.shape:
            raise ValueError(
                f"left, right: expected two (B, 3, H, W) batches of one shape, got {_shape(left)} and {_shape(right)}"
            )
        return list(zip(left.unbind(0), right.unbind(0), strict=True))
    if len(left) != len(right) or not len(left):
        raise ValueError(f"left, right: expected two sequences of B >= 1 images, got {len(left)} and {len(right)}")
    for i, (lf, rt) in enumerate(zip(left, right, strict=True)):
        if not isinstance(lf, Tensor) or not isinstance(rt, Tensor) or lf.dim() != 3 or rt.shape != lf.shape:
            raise ValueError(
                f"left[{i}], right[{i}]: expected two (3, H, W) images of one shape, got {_shape(lf)} and {_shape(rt)}"
            )
    return list(zip(left, right, strict=True))


def _shape(x: object) -> object:
    return tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
