"""MIDAS targets built during training, without a cache: :class:`OnlineTarget`.

The offline path runs every member over every full image once and caches the target, which
forbids augmentations that move pixels. :class:`OnlineTarget` builds the target in the training
step instead, from the batch the student sees after the geometric augmentation (crop, scale,
flip) and before the student-only photometric one (colour jitter, occlusion): the frozen
members run in eval mode under ``torch.inference_mode()`` (optionally under autocast, or
compiled) and the target (:class:`~midas_loss.target.MidasTarget`) is built on the same device.

Windows. A member run on the crop alone misses what lies outside it: worst are left-image
pixels whose match in the right image falls left of the crop. Given the uncropped images and
each sample's crop, the members run on a *window* around the crop: wider to the left by the
disparity range (D pixels), by ``margin`` pixels on the other sides (and to the left beyond
the disparity range). Near a border the window moves inside the image and keeps its size
(:func:`~midas_loss.online_windows.shifted_window`), so the windows of a batch have one size
and each member runs once on all of them, stacked; samples whose windows still differ (images
smaller than the window, images of mixed sizes) form one group per size. The running itself is
generation's (:func:`midas_loss.offline.inference.run_padded`: pad to ``pad_to``, run, crop
back), so on full images the online target equals the one generation builds, bit for bit, for
members whose forward does not depend on the batch size (or with ``batch_members=False``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .core.checks import (
    assert_volume_values,
    check_choice,
    check_member_values,
    check_number,
)
from .core.schedule import device_schedule
from .core.slots import pad_slots
from .distillation import DistillationTarget
from .family import target_kind, uses_members
from .offline.inference import PRECISIONS, Precision, autocast_dtype, run_padded
from .online_windows import (
    WINDOWS,
    WindowRule,
    crop_window,
    cut,
    plan_windows,
    stack_windows,
)
from .target import MidasTarget

__all__ = ["OnlineTarget", "crop_window"]


class OnlineTarget(nn.Module):
    """MIDAS target parameters from frozen ensemble members, built in the training step.

    One step costs one call of each member per window size (one for a batch of one image size:
    M calls, not M x B), one target call (or one per ``target_batch_size`` samples) and no host
    synchronisation of its own on an accelerator: the windows are planned from the crops' host
    integers, cut as views and stacked, the volumes cut back the same way and checked on the
    device (``check_values``), nothing is read back.
    The target may synchronise: :class:`~midas_loss.MidasTarget` does not when its
    ``max_modes`` and ``max_clusters`` are fixed (else it reads the numbers of modes and of
    clusters back, once per row chunk each). Fixing them costs memory, not operations: the
    members' modes take M x B x ``max_modes`` x 3 x h x w floats (9 members, 8 samples, 16
    modes at 256 x 512: 1.8 GB in float32) and the target B x ``max_clusters`` x 3 x h x w
    (uncapped, the data's largest numbers take their place), the same ATen operations less the
    read-backs (``docs/online.md``); but a cap on the modes is a change of method (see
    :data:`~midas_loss.target.DEFAULT_MAX_MODES`).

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
        precision: The members' autocast: ``"fp32"`` (none), ``"bf16"`` or ``"fp16"``; their
            volumes are cast to float32 and the target is built in float32.
        target_batch_size: How many samples run through the members and the target at once
            (None: the whole batch). The volumes take M x B x D x h' x w' floats on the
            windows; 1 holds one sample's, at the cost of one member and target call per
            sample. The parameters are the same either way (padded to one K).
        windows: ``"shifted"``: windows of one size, moved inside the image near a border;
            ``"clipped"``: cut at the border (smaller windows there, so more groups and member
            calls; the rule before windows were batched).
        batch_members: Run each member once per group of windows (True), or once per sample
            (False: what ``midas-loss generate`` does, for members whose result depends on the
            batch size through their convolution algorithms).
        compile_members: Call the members through ``torch.compile`` (their weights and state
            stay those of ``members``; each new window size or group size compiles again).
        compile_options: Keyword arguments of ``torch.compile`` (``mode``, ``backend``,
            ``dynamic``, ...), with ``compile_members``.
        check_values: Check that the members' volumes are finite and non-negative (False:
            trusted). On an accelerator's schedule (a GPU, or ``MIDAS_SCHEDULE=device``) without
            a host synchronisation: ``torch._assert_async``, 5 operations per member and target
            call; on CUDA a failure is a device-side assertion, after which the process must
            restart (see :func:`~midas_loss.core.checks.assert_volume_values`). On the CPU's
            schedule, the detailed check (one read-back per target call).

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
        windows: WindowRule = "shifted",
        batch_members: bool = True,
        compile_members: bool = False,
        compile_options: Mapping[str, Any] | None = None,
        check_values: bool = True,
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
        self.windows: WindowRule = check_choice("windows", windows, WINDOWS)  # type: ignore[assignment]
        self.target_batch_size = (
            None if target_batch_size is None
            else int(check_number("target_batch_size", target_batch_size, minimum=1, integer=True))
        )
        if compile_options is not None and not compile_members:
            raise ValueError(f"compile_options: expected None without compile_members=True, got {dict(compile_options)}")
        self.precision: Precision = precision
        self.batch_members = bool(batch_members)
        self.check_values = bool(check_values)
        self.members = nn.ModuleList(members)
        self.members.requires_grad_(False)
        self.target = target
        self.needs_members = needs_members
        # Plain list (not submodules): the compiled wrappers share the members' parameters.
        self._runners: list[nn.Module] = (
            [torch.compile(m, **dict(compile_options or {})) for m in self.members] if compile_members  # type: ignore[misc]
            else list(self.members)
        )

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
        sizes = _image_sizes(left, right)
        b = len(sizes)
        if crops is None:
            if len(set(sizes)) != 1:
                raise ValueError(
                    f"crops: expected crops when the images differ in size, got None for sizes {sorted(set(sizes))}"
                )
            crops = [(0, 0, *size) for size in sizes]
        if len(crops) != b:
            raise ValueError(f"crops: expected {b} crops (one per sample), got {len(crops)}")
        crop_sizes = {(int(c[2]), int(c[3])) for c in crops}
        if len(crop_sizes) != 1:
            raise ValueError(f"crops: expected one crop size for the batch, got {sorted(crop_sizes)}")
        (h, w), = crop_sizes
        if disp.shape != (b, h, w):
            raise ValueError(f"disp: expected shape {(b, h, w)} (B and the crop size), got {tuple(disp.shape)}")
        crops = [tuple(int(v) for v in c) for c in crops]
        for i, (crop, size) in enumerate(zip(crops, sizes, strict=True)):
            _check_crop(i, crop, size)
        device = left.device if isinstance(left, Tensor) else left[0].device
        if not self.needs_members:
            with torch.inference_mode():
                out = self.target(None, disp.to(device, torch.float32), num_bins=self.num_bins)
            return out.clone()
        per_call = self.target_batch_size or b
        done = []
        for s0 in range(0, b, per_call):
            s1 = min(b, s0 + per_call)
            part = (left, right) if (s0, s1) == (0, b) else (left[s0:s1], right[s0:s1])
            vols = self._volumes(*part, sizes[s0:s1], crops[s0:s1], (h, w))
            done.append(self._target(vols, disp[s0:s1].to(vols[0].device, torch.float32)))
        if len(done) == 1:
            out = done[0]
        elif done[0].dim() == 4:  # dense targets: one D
            out = torch.cat(done)
        else:
            k = max(int(p.shape[1]) for p in done)
            out = torch.cat([pad_slots(p, k) for p in done])
        return out.clone()  # a normal tensor, usable in autograd as a constant

    def _volumes(
        self,
        left: Tensor | Sequence[Tensor],
        right: Tensor | Sequence[Tensor],
        sizes: list[tuple[int, int]],
        crops: list[tuple[int, ...]],
        crop_size: tuple[int, int],
    ) -> list[Tensor]:
        """The members' volumes of the samples' crops: each member once per window size, its
        window volumes cut back to the crops before the next member runs (one member's window
        volumes held at a time).

        Shape:
            - output: M x (n, D, h, w), n the samples, in their order
        """
        groups = plan_windows(sizes, crops, self.num_bins, self.margin, self.windows)  # type: ignore[arg-type]
        windows = [(stack_windows(left, g), stack_windows(right, g)) for g in groups]
        where = sorted((i, gi, pos, off) for gi, g in enumerate(groups)
                       for pos, (i, off) in enumerate(zip(g.samples, g.offsets, strict=True)))
        out = []
        for k, member in enumerate(self._runners):
            runs = [self._run(k, member, lf, rt) for lf, rt in windows]
            if len(groups) == 1 and len(set(groups[0].offsets)) == 1:  # one cut for the whole batch
                out.append(cut(runs[0], groups[0].offsets[0], crop_size).contiguous())
            else:
                out.append(torch.stack([cut(runs[gi], off, crop_size, pos) for _, gi, pos, off in where]))
        return out

    def _run(self, k: int, member: nn.Module, left: Tensor, right: Tensor) -> Tensor:
        """Member ``k`` on a stack of windows (one call, or one per window when not
        ``batch_members``), padded to ``pad_to`` and cropped back; float32.

        Shape:
            - left, right: (G, 3, h', w')
            - output: (G, D, h', w')
        """
        cast = autocast_dtype(self.precision)
        pieces = [(left, right)] if self.batch_members or left.shape[0] == 1 else [
            (left[j : j + 1], right[j : j + 1]) for j in range(left.shape[0])]
        with torch.inference_mode():
            vols = [run_padded(member, lf, rt, pad_to=self.pad_to, cast=cast, who=f"ensemble member {k}")
                    for lf, rt in pieces]
        v = vols[0] if len(vols) == 1 else torch.cat(vols)
        if v.shape[1] != self.num_bins:
            raise ValueError(f"members: expected D = {self.num_bins} bins (the student's), got {v.shape[1]}"
                             + (f" from member {k}" if k else ""))
        return v

    def _target(self, vols: list[Tensor], disp: Tensor) -> Tensor:
        """The target of consecutive samples from their members' volumes, checked first when
        ``check_values`` (the target itself then checks nothing again)."""
        with torch.inference_mode():
            if self.check_values and device_schedule(vols[0].device):
                for k, v in enumerate(vols):
                    assert_volume_values(f"members[{k}]", v)
            elif self.check_values:
                check_member_values("members", vols)
            if isinstance(self.target, (MidasTarget, DistillationTarget)):
                return self.target(vols, disp, check_values=False)
            return self.target(vols, disp)


def _check_crop(i: int, crop: Sequence[int], image: tuple[int, int]) -> None:
    """Crop ``i`` ``(y0, x0, h, w)`` lies inside its (H, W) image."""
    y0, x0, h, w = (int(v) for v in crop)
    if y0 < 0 or x0 < 0 or y0 + h > image[0] or x0 + w > image[1]:
        raise ValueError(f"crops[{i}]: expected a crop inside the {image[0]}x{image[1]} image, got {tuple(crop)}")


def _image_sizes(left: Tensor | Sequence[Tensor], right: Tensor | Sequence[Tensor]) -> list[tuple[int, int]]:
    """The (H_i, W_i) of the batch's image pairs, from two (B, 3, H, W) batches or two
    sequences of (3, H_i, W_i) images.

    Raises:
        ValueError: Batches of different shapes, sequences of different lengths, or a pair
            whose images are not two (3, H, W) images of one shape.
    """
    if isinstance(left, Tensor) or isinstance(right, Tensor):
        if not (isinstance(left, Tensor) and isinstance(right, Tensor)) or left.dim() != 4 or right.shape != left.shape:
            raise ValueError(
                f"left, right: expected two (B, 3, H, W) batches of one shape, got {_shape(left)} and {_shape(right)}"
            )
        return [(int(left.shape[2]), int(left.shape[3]))] * int(left.shape[0])
    if len(left) != len(right) or not len(left):
        raise ValueError(f"left, right: expected two sequences of B >= 1 images, got {len(left)} and {len(right)}")
    for i, (lf, rt) in enumerate(zip(left, right, strict=True)):
        if not isinstance(lf, Tensor) or not isinstance(rt, Tensor) or lf.dim() != 3 or rt.shape != lf.shape:
            raise ValueError(
                f"left[{i}], right[{i}]: expected two (3, H, W) images of one shape, got {_shape(lf)} and {_shape(rt)}"
            )
    return [(int(lf.shape[1]), int(lf.shape[2])) for lf in left]


def _shape(x: object) -> object:
    return tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
