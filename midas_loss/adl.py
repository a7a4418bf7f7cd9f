"""ADL's adaptive multi-modal ground truth (Xu et al., "Unambiguous Pyramid Cost Volumes and
Multi-Modal Ground Truth for Stereo Matching" / ADL, CVPR 2024): :func:`adl_target`, :class:`ADLTarget`.

The paper's Table 3 baseline. ADL models each pixel's ground truth from the labels of a 1 x 9
window around it (no ensemble): the labels are clustered along the disparity axis, the centre's
cluster keeps weight 0.8 and the other clusters share 0.2 in proportion to their sizes, and
every cluster is a Laplacian (b = 0.8) at its mean; the centre's mode sits on the label itself.

The rules here are those of the authors' release (``losses/gt_distribution.py``,
``Adaptive_Multi_Modal_Cross_Entropy_Loss``), which its training script calls after setting
invalid labels (``<= 0`` or ``>= max_disp``) to 0:

1. The window is read with reflect padding at the image's left and right edges (a label near
   the edge can count twice).
2. Clusters are taken one after another, as many as the window has labels. The first starts at
   the centre label ``c``, every later one at the largest label not yet clustered. A cluster
   starts as the labels in ``(max(s - r, 1e-6), min(s + r, D - 1))`` (``s`` its start, ``r = 3``,
   both bounds strict) and grows to the labels in ``(max(lo - r, 0), min(hi + r, D - 1))``, with
   ``lo``, ``hi`` its smallest and largest member, until it stops changing; its members leave the
   window. So zeros (invalid labels) never cluster, and neither does a label ``>= D - 1``; such a
   label, once it is the largest left, is every later cluster's start and keeps them empty, as in
   the release.
3. With ``n_k`` labels in cluster ``k`` and ``N = sum_k n_k``, the weights are
   ``w_0 = 0.8 + 0.2 (n_0 - 1) / max(N - 1, 1)`` and ``w_k = 0.2 n_k / max(N - 1, 1)``; the
   ``top_k`` largest are kept (all by default, the release's 9 of 9) and divided by
   ``max(sum_k w_k, 1)``, *not* by their sum.
4. Mode ``k`` is ``(w_k, mean of its labels, 0.8)``; mode 0 is at the centre label ``c``.

Where the window holds no other clustered label the weights sum to 0.8 (0.6 if the centre label is
``>= D - 1``): the release's target is then not a distribution. To train with exactly that target,
render and train it with ``normalize=False`` (:func:`~midas_loss.render_mixture`,
:class:`~midas_loss.MixtureLaplacianCE`), which divides by ``max(sum w, 1)``;
:attr:`ADLTarget.normalize` says so and :func:`~midas_loss.loss_for_target` follows it. With the
default ``normalize=True`` those pixels are normalised to 1 instead.

Differences from the release, deliberate: the release hard-codes 192 bins (its ``disp >= 192``
test and its sentinel in the cluster growth); here ``D = num_bins`` comes from the caller, which at
D = 192 is the release itself. Invalid labels (non-finite, ``<= 0``, ``>= D``) are zeroed here
(the release's training script does it before the call) and the input is never modified (the
release writes into it). Pixels whose own label is invalid get empty slots ``(0, 0, 1)``.

Back-ends (``backend=``, as for :func:`~midas_loss.midas_target`): the vectorised torch code runs
everywhere and is the reference; on a CPU with numba installed, ``backend="auto"`` runs a
compiled per-pixel kernel instead (:mod:`midas_loss.kernels.adl_numba`; float16/bfloat16
labels are converted to float32 first, as the torch code does). Both give the same cluster
sizes, weights and scales bit for bit; a cluster's mean may differ in its last bit or two
(the torch code's sum over the window adds in another order), which moves the rendered target
by less than 1e-6. The accelerator's schedule (any non-CPU tensor, or ``MIDAS_SCHEDULE=device``)
always takes the torch code, and ``backend="numba"`` is refused there.

Cost of the torch code: vectorised over pixels; the only loops are over the window (clusters x
growth steps, at most ``window x (window - 1)``), none over pixels and no host
synchronisation. Under the device schedule the default 1 x 9 window costs 621 ATen operations
whatever the image size (``tests/test_adl.py``). Memory: a few (B, window, H, W) tensors. The
compiled kernel costs a few hundred comparisons per pixel and no memory beyond the output
(timings of both: ``docs/baselines.md``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .core.checks import (
    check_choice,
    check_disparity,
    check_floating,
    check_members,
    check_number,
    check_rank,
    shape_of,
)
from .core.dtypes import compute_dtype
from .core.masks import valid_disparity
from .core.slots import EMPTY_SLOT
from .kernels.runtime import BACKENDS, Backend, use_numba

__all__ = ["ADLTarget", "adl_target"]

#: The release's lower bound of a cluster's first step (its ``clamp(min=1e-6)``).
_FIRST_LOW = 1e-6


def _check_options(window: Any, radius: Any, center_weight: Any, scale: Any, top_k: Any) -> None:
    window = check_number("window", window, minimum=1, integer=True)
    if window % 2 == 0:
        raise ValueError(f"window: expected an odd window width, got {window}")
    check_number("radius", radius, minimum=0.0, strict_min=True)
    check_number("center_weight", center_weight, minimum=0.5, maximum=1.0)
    check_number("scale", scale, minimum=0.0, strict_min=True)
    if top_k is not None:
        check_number("top_k", top_k, minimum=1, maximum=window, integer=True)


def adl_target(
    disp: Tensor,
    num_bins: int,
    *,
    window: int = 9,
    radius: float = 3.0,
    center_weight: float = 0.8,
    scale: float = 0.8,
    top_k: int | None = None,
    backend: Backend = "auto",
) -> Tensor:
    """ADL's adaptive multi-modal target as mixture parameters (see the module docstring).

    Args:
        disp: Ground-truth disparity in bins; non-finite, ``<= 0`` and ``>= num_bins`` mark
            invalid labels (zeroed, as the release's training script does).
        num_bins: D, the disparity bins (the release hard-codes 192; here it is the caller's).
            At least ``2 * radius``, so that an empty cluster stays empty as in the release.
        window: Width of the 1 x ``window`` label window (odd; the release's 9). The image must
            be wider than ``window // 2`` (reflect padding).
        radius: The clustering radius along the disparity axis (the release's epsilon, 3).
        center_weight: Weight of the centre's cluster (0.8); the others share the rest.
        scale: Laplace scale of every mode (0.8).
        top_k: Clusters kept by weight (None: all ``window``, the release's default).
        backend: ``"auto"``: the compiled numba kernel for CPU labels when numba is installed
            (``pip install "midas-loss[fast]"``) and the labels need no gradient, else the
            vectorised torch code; ``"torch"`` or ``"numba"`` force one (``"numba"`` raises
            where it cannot run: numba missing, labels not on the CPU, or the device schedule).
            The same target either way (see the module docstring).

    Returns:
        Mode parameters (w, mu, b), the centre label's mode in slot 0, in float32 (float64 for
        float64 labels). Weights sum to at most 1: render with ``normalize=False`` for the
        release's target.

    Raises:
        ValueError: An option out of range, a width ``<= window // 2``, an unknown ``backend``
            or ``backend="numba"`` where it cannot run.
        TypeError: ``disp`` is not a floating tensor.

    Shape:
        - disp: (B, H, W)
        - output: (B, window, 3, H, W)

    Example:
        >>> disp = torch.tensor([[[10.0, 10.5, 11.0, 30.0, 30.5, 10.2, 10.1, 9.9, 10.0, 10.3]]])
        >>> params = adl_target(disp, 48)
        >>> params.shape, round(float(params[0, 0, 0, 0, 4]), 4)  # pixel 4: {30, 30.5} and 7 others
        (torch.Size([1, 9, 3, 1, 10]), 0.825)
    """
    check_choice("backend", backend, BACKENDS)
    d = int(check_number("num_bins", num_bins, minimum=1, integer=True))
    _check_options(window, radius, center_weight, scale, top_k)
    disp = check_rank("disp", check_floating("disp", disp), 3, "(B, H, W)")
    if d < 2 * radius:
        raise ValueError(f"num_bins: expected at least 2 * radius = {2 * radius} bins, got {d}")
    pad = window // 2
    if disp.shape[2] <= pad:
        raise ValueError(
            f"disp: expected a width > window // 2 = {pad} (reflect padding), got shape {shape_of(disp)}"
        )
    dtype = compute_dtype(disp.dtype)
    x = disp.to(dtype)
    if use_numba(backend, x):
        from .kernels.adl_numba import adl_target_numba

        return adl_target_numba(
            x, d, window=int(window), radius=float(radius), center_weight=float(center_weight),
            scale=float(scale), top_k=None if top_k is None else int(top_k),
        )
    valid = valid_disparity(x, d)
    x = torch.where(valid, x, torch.zeros((), dtype=dtype, device=x.device))
    # (B, N, H, W): entry k is the label at column offset k - pad, reflected at the edges.
    labels = F.pad(x.unsqueeze(1), (pad, pad, 0, 0), mode="reflect").unfold(3, window, 1)
    labels = labels.squeeze(1).permute(0, 3, 1, 2)
    left = labels
    # The growth tests both bounds at once on (left, -left): ``left > max(lo - r, 0)`` and
    # ``-left > max(-hi - r, -(D - 1))``, i.e. ``left < min(hi + r, D - 1)`` (negation is exact).
    # Non-members read as ``D`` for the smallest member and 0 for the largest (the release's).
    sentinel = torch.tensor([float(d), 0.0], dtype=dtype, device=x.device).view(2, 1, 1, 1, 1)
    floor = torch.tensor([0.0, -float(d - 1)], dtype=dtype, device=x.device).view(2, 1, 1, 1, 1)
    first_floor = torch.tensor([_FIRST_LOW, -float(d - 1)], dtype=dtype, device=x.device).view(2, 1, 1, 1, 1)
    counts, means = [], []
    member: Tensor | None = None
    for _ in range(window):
        if member is None:
            start = x.unsqueeze(1)
        else:
            left = left * ~member
            start = left.amax(1, keepdim=True)
        signed = torch.stack((left, -left))
        bounds = torch.stack((start, -start)).sub_(radius).clamp_(min=first_floor)
        member = (signed > bounds).all(0)
        for _ in range(window - 1):  # the growth has reached its fixed point after window - 1 steps
            ends = torch.where(member, signed, sentinel).amin(2, keepdim=True)  # (lo, -hi)
            member = (signed > ends.sub_(radius).clamp_(min=floor)).all(0)
        n = member.sum(1)
        counts.append(n)
        means.append((labels * member).sum(1) / n.clamp(min=1))
    n_k = torch.stack(counts, 1).to(dtype)  # (B, N, H, W)
    share = (1.0 - center_weight) / (n_k.sum(1, keepdim=True) - 1.0).clamp(min=1.0)
    w = share * n_k
    w[:, 0] += center_weight - share[:, 0]
    if top_k is not None and top_k < window:
        values, index = torch.topk(w, k=top_k, dim=1)
        w = torch.zeros_like(w).scatter_(1, index, values)
    w = w / w.sum(1, keepdim=True).clamp(min=1.0)
    mu = torch.stack(means, 1)
    mu[:, 0] = x
    keep = (w > 0) & valid.unsqueeze(1)
    params = torch.stack(
        (
            torch.where(keep, w, EMPTY_SLOT[0]),
            torch.where(keep, mu, EMPTY_SLOT[1]),
            torch.where(keep, torch.full_like(w, scale), EMPTY_SLOT[2]),
        ),
        2,
    )
    return params


class ADLTarget(nn.Module):
    """Module form of :func:`adl_target`: ADL's multi-modal target, a member of the target family.

    It needs no ensemble: ``forward`` takes the family's ``(member_probs, disp)`` and reads only
    D from the volumes (``member_probs`` may be None when ``num_bins`` is given here or to
    ``forward``). Train it with :func:`~midas_loss.loss_for_target` (``MixtureLaplacianCE`` with
    ``normalize=False``, the release's target).

    Args:
        num_bins: D (None: from the volumes, or ``forward``'s ``num_bins``).
        window: See :func:`adl_target`.
        radius: See :func:`adl_target`.
        center_weight: See :func:`adl_target`.
        scale: See :func:`adl_target`.
        top_k: See :func:`adl_target`.
        backend: ``"auto"``, ``"torch"`` or ``"numba"`` (see :func:`adl_target`); not part of
            :attr:`hparams`, since it does not change the target.

    Shape:
        - member_probs: None, or M x (B, D, H, W) (only D is used)
        - disp: (B, H, W)
        - output: (B, window, 3, H, W)
    """

    output_kind = "params"
    uses_members = False
    normalize = False

    def __init__(
        self,
        num_bins: int | None = None,
        *,
        window: int = 9,
        radius: float = 3.0,
        center_weight: float = 0.8,
        scale: float = 0.8,
        top_k: int | None = None,
        backend: Backend = "auto",
    ) -> None:
        super().__init__()
        check_choice("backend", backend, BACKENDS)
        if num_bins is not None:
            num_bins = int(check_number("num_bins", num_bins, minimum=1, integer=True))
        _check_options(window, radius, center_weight, scale, top_k)
        self.num_bins = num_bins
        self.window = int(window)
        self.radius = float(radius)
        self.center_weight = float(center_weight)
        self.scale = float(scale)
        self.top_k = None if top_k is None else int(top_k)
        self.backend: Backend = backend

    @property
    def hparams(self) -> dict[str, Any]:
        """What shapes the target (recorded with caches)."""
        return {
            "target": "adl",
            "window": self.window,
            "radius": self.radius,
            "center_weight": self.center_weight,
            "scale": self.scale,
            "top_k": self.top_k,
        }

    def extra_repr(self) -> str:
        return f"num_bins={self.num_bins}, " + ", ".join(f"{k}={v}" for k, v in self.hparams.items() if k != "target")

    def forward(
        self, member_probs: Sequence[Tensor] | Tensor | None, disp: Tensor, *, num_bins: int | None = None
    ) -> Tensor:
        """See :func:`adl_target`; D from ``num_bins``, else the module's, else the volumes'."""
        bins = [int(v) for v in (num_bins, self.num_bins) if v is not None]
        if member_probs is not None:
            members = check_members("member_probs", member_probs, check_values=False)
            bins.append(int(members[0].shape[1]))
            b, _, h, w = members[0].shape
            check_disparity("disp", disp, b, h, w)
        if not bins:
            raise ValueError("num_bins: expected D from ADLTarget(num_bins=...), forward's num_bins or the volumes, got none")
        if len(set(bins)) > 1:
            raise ValueError(f"num_bins: expected one D, got {bins} (arguments, module, volumes)")
        return adl_target(
            disp, bins[0], window=self.window, radius=self.radius, center_weight=self.center_weight,
            scale=self.scale, top_k=self.top_k, backend=self.backend,
        )
