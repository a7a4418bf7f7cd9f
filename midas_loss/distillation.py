"""Ensemble knowledge distillation targets: :func:`distillation_target`, :class:`DistillationTarget`.

The paper's Table 4 baselines: dense targets (B, D, H, W) taken straight from the members'
distributions, superimposed rather than fused in Laplace parameter space as MIDAS does. Each
member's volume ``p_m`` is first normalised per pixel to sum 1; the target is
``t = sum_m a_m p_m`` with per-pixel member weights ``a_m >= 0``, ``sum_m a_m = 1``, normalised
once more (rounding) so that every pixel with mass sums to 1:

* ``"kd"`` (Hinton, Vinyals & Dean, "Distilling the Knowledge in a Neural Network", 2015): one
  teacher, ``a = onehot(member)``; the target is that member's distribution.
* ``"average"`` (You, Xu, Xu & Tao, "Learning from Multiple Teacher Networks", KDD 2017): the
  members' mean, ``a_m = 1 / M``.
* ``"entropy"`` (entropy-based fusion, the paper's Table 4): a member counts more where it is
  sure, ``a_m = softmax_m(-H_m / T)`` with ``H_m = -sum_d p_m(d) log p_m(d)`` (nats, ``0 log 0 =
  0``) and temperature ``T`` (1 by default). The paper names the method but not its weighting;
  this is the softmax over negative entropies, decreasing in ``H_m``.
* ``"confidence"`` (CA-MKD: Zhang, Chen & Wang, "Confidence-Aware Multi-Teacher Knowledge
  Distillation", ICASSP 2022): a member counts more where it agrees with the label,
  ``a_m = (1 - softmax_m(CE_m)) / (M - 1)`` with ``CE_m = -sum_d y(d) log p_m(d)`` against the
  label's uni-modal Laplacian ``y = softmax_d(-|d - disp| / label_scale)`` (CA-MKD's equation 2;
  ``a = 1`` for one member). Pixels without a valid label (non-finite, ``<= 0``, ``>= D``) take
  the mean (the loss does not use them).

Identical members give that member for every method. Probabilities enter logs clamped at the
compute dtype's smallest normal number. Cost: fixed per member (a loop over the M members, none
over pixels, no host synchronisation beyond the optional value check): under the device schedule
``a + b M`` ATen operations whatever the image size (``tests/test_distillation.py``): ``kd`` 3,
``average`` 5 + 4 M, ``entropy`` 9 + 13 M, ``confidence`` 56 + 13 M. Memory: the
(B, D, H, W) target in float32 (float64 for float64 volumes) and one member's normalised copy at a
time (two for ``"entropy"`` and ``"confidence"``, which read each member twice); at SceneFlow
size (D = 192, 540 x 960) a target is 0.4 GB, so train these online
(:class:`~midas_loss.OnlineTarget`) rather than from a cache.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from .core.checks import (
    check_choice,
    check_disparity,
    check_member_values,
    check_members,
    check_number,
)
from .core.dtypes import compute_dtype
from .core.masks import valid_disparity
from .mixture import laplacian_log_normalizer

__all__ = ["DISTILLATION_METHODS", "DistillationMethod", "DistillationTarget", "distillation_target"]

DistillationMethod = Literal["kd", "average", "entropy", "confidence"]
#: The distillation methods of the paper's Table 4.
DISTILLATION_METHODS: tuple[str, ...] = ("kd", "average", "entropy", "confidence")


def _normalised(p: Tensor, dtype: torch.dtype) -> Tensor:
    """One member's volume in ``dtype``, each pixel divided by its sum (zero pixels stay zero)."""
    q = p.to(dtype)
    return q / q.sum(1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)


def _log(p: Tensor) -> Tensor:
    return p.clamp_min(torch.finfo(p.dtype).tiny).log()


def _label_distribution(disp: Tensor, num_bins: int, scale: float, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """The label's discrete Laplacian (B, D, H, W) and the valid-label mask (B, H, W)."""
    y = disp.to(dtype)
    valid = valid_disparity(y, num_bins)
    y = torch.where(valid, y, torch.zeros((), dtype=dtype, device=y.device)).unsqueeze(1)
    bins = torch.arange(num_bins, dtype=dtype, device=y.device).view(1, -1, 1, 1)
    log_t = (bins - y).abs_().mul_(-1.0 / scale).sub_(laplacian_log_normalizer(y, scale, num_bins))
    return log_t.exp_(), valid


def _entropy_weights(members: list[Tensor], temperature: float, dtype: torch.dtype) -> Tensor:
    """``"entropy"``'s member weights (M, B, 1, H, W): ``softmax_m(-H_m / T)``."""
    scores = []
    for p in members:
        q = _normalised(p, dtype)
        scores.append(-(q * _log(q)).sum(1))
    return torch.softmax(torch.stack(scores).mul_(-1.0 / temperature), 0).unsqueeze(2)


def _confidence_weights(members: list[Tensor], disp: Tensor, label_scale: float, dtype: torch.dtype) -> Tensor:
    """``"confidence"``'s member weights (M, B, 1, H, W): CA-MKD's ``(1 - softmax_m(CE_m)) / (M - 1)``."""
    m = len(members)
    target, valid = _label_distribution(disp, int(members[0].shape[1]), label_scale, dtype)
    ce = torch.stack([-(target * _log(_normalised(p, dtype))).sum(1) for p in members])
    if m == 1:
        return torch.ones_like(ce).unsqueeze(2)
    a = (1.0 - torch.softmax(ce, 0)) / (m - 1)
    return torch.where(valid, a, 1.0 / m).unsqueeze(2)


def distillation_target(
    member_probs: Sequence[Tensor] | Tensor,
    disp: Tensor | None = None,
    *,
    method: DistillationMethod = "average",
    member: int = 0,
    temperature: float = 1.0,
    label_scale: float = 0.8,
    check_values: bool = True,
) -> Tensor:
    """A dense distillation target from the members' volumes (see the module docstring).

    Args:
        member_probs: M probability volumes of one shape (or one (M, B, D, H, W) tensor).
        disp: Ground-truth disparity; required by ``"confidence"``, checked when given.
        method: ``"kd"``, ``"average"``, ``"entropy"`` or ``"confidence"``.
        member: ``"kd"``'s teacher, an index into the members (negative counts from the end).
        temperature: ``"entropy"``'s temperature ``T > 0``.
        label_scale: ``"confidence"``'s Laplace scale of the label distribution (0.8).
        check_values: Validate that the volumes are finite and non-negative (one sync).

    Returns:
        The target in float32 (float64 for float64 volumes); each pixel sums to 1, except those
        where the weighted members have no mass (all zeros).

    Shape:
        - member_probs: M x (B, D, H, W) or (M, B, D, H, W)
        - disp: (B, H, W)
        - output: (B, D, H, W)

    Example:
        >>> a = torch.softmax(torch.randn(1, 16, 2, 2), 1)
        >>> bool(torch.allclose(distillation_target([a, a], method="entropy"), a))
        True
    """
    check_choice("method", method, DISTILLATION_METHODS)
    check_number("member", member, integer=True)
    check_number("temperature", temperature, minimum=0.0, strict_min=True)
    check_number("label_scale", label_scale, minimum=0.0, strict_min=True)
    members = check_members("member_probs", member_probs, check_values=False)
    b, d, h, w = members[0].shape
    if disp is not None:
        disp = check_disparity("disp", disp, b, h, w)
        if disp.device != members[0].device:
            raise ValueError(f"disp: expected device {members[0].device} (that of the volumes), got {disp.device}")
    elif method == "confidence":
        raise ValueError("disp: method='confidence' weighs the members by their fit to the label, got None")
    m = len(members)
    if not -m <= member < m:
        raise ValueError(f"member: expected an index into the {m} members, got {member}")
    if check_values:
        check_member_values("member_probs", members)
    dtype = compute_dtype(*(x.dtype for x in members))
    if method == "kd":
        return _normalised(members[member], dtype)
    out = torch.zeros((b, d, h, w), dtype=dtype, device=members[0].device)
    if method == "average":
        for p in members:
            out += _normalised(p, dtype)
        out /= m
    else:
        if method == "entropy":
            weights = _entropy_weights(members, float(temperature), dtype)
        else:
            assert disp is not None  # refused above
            weights = _confidence_weights(members, disp, float(label_scale), dtype)
        for a, p in zip(weights.unbind(0), members, strict=True):
            out += a * _normalised(p, dtype)
    return out / out.sum(1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)


class DistillationTarget(nn.Module):
    """Module form of :func:`distillation_target`, a member of the target family (dense kind).

    Args:
        method: ``"kd"``, ``"average"``, ``"entropy"`` or ``"confidence"``.
        member: See :func:`distillation_target` (refused away from its default by a method
            that does not use it, as are the next two).
        temperature: See :func:`distillation_target`.
        label_scale: See :func:`distillation_target`.

    Shape:
        - member_probs: M x (B, D, H, W) or (M, B, D, H, W)
        - disp: (B, H, W)
        - output: (B, D, H, W), for :class:`~midas_loss.DistributionCE`
    """

    output_kind = "dense"
    uses_members = True
    normalize = True

    def __init__(
        self,
        method: DistillationMethod = "average",
        *,
        member: int = 0,
        temperature: float = 1.0,
        label_scale: float = 0.8,
    ) -> None:
        super().__init__()
        check_choice("method", method, DISTILLATION_METHODS)
        check_number("member", member, integer=True)
        check_number("temperature", temperature, minimum=0.0, strict_min=True)
        check_number("label_scale", label_scale, minimum=0.0, strict_min=True)
        for name, value, default, user in (
            ("member", member, 0, "kd"),
            ("temperature", temperature, 1.0, "entropy"),
            ("label_scale", label_scale, 0.8, "confidence"),
        ):
            if value != default and method != user:
                raise ValueError(f"{name}: expected only with method={user!r}, got {value!r} with method={method!r}")
        self.method: DistillationMethod = method
        self.member = int(member)
        self.temperature = float(temperature)
        self.label_scale = float(label_scale)

    @property
    def hparams(self) -> dict[str, Any]:
        """What shapes the target: the method and the option it uses."""
        extra = {"kd": {"member": self.member}, "entropy": {"temperature": self.temperature},
                 "confidence": {"label_scale": self.label_scale}}.get(self.method, {})
        return {"target": self.method, **extra}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.hparams.items())

    def forward(
        self, member_probs: Sequence[Tensor] | Tensor, disp: Tensor | None = None, *, check_values: bool = True
    ) -> Tensor:
        """See :func:`distillation_target` (``check_values=False``: the volumes were checked already)."""
        return distillation_target(
            member_probs, disp, method=self.method, member=self.member,
            temperature=self.temperature, label_scale=self.label_scale, check_values=check_values,
        )
