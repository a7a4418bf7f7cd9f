"""Supervised heads of the upstream networks and the loss that replaces their smooth-L1.

A :class:`HeadLayout` says, for one upstream network in training mode, which outputs it
returns (in order), in which order it calls its disparity regression (the order the
:class:`~midas_loss.adapters.capture.VolumeCapture` records the volumes in), the upstream
deep-supervision weight of each output, and which outputs have no volume (PCWNet's residual
refinement ``disp_finetune``, which keeps its smooth-L1 term).

:func:`adapter_loss` combines the captured volumes, put in the order of the returned outputs,
with :func:`~midas_loss.losses.mixture_laplacian_ce` (``"midas"``),
:func:`~midas_loss.losses.laplacian_ce` (``"laplacian"``) or the loss of the paper's baselines'
targets (:func:`~midas_loss.loss_for_target`: ``"adl"``, ADL's target built from the label,
trained with ``MixtureLaplacianCE(normalize=False)``; ``"distill"``, a dense distillation target,
trained with :class:`~midas_loss.DistributionCE`) and adds the smooth-L1 terms of the
volume-less outputs; :func:`volume_loss` and :func:`residual_loss` are its two parts, which
:class:`~midas_loss.adapters.loss.AdapterLoss` also computes one ``DataParallel`` replica at a
time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.checks import check_choice, check_number, check_tensor
from ..estimators import soft_argmin
from ..family import loss_for_target
from ..losses import laplacian_ce, mixture_laplacian_ce
from .baselines import baseline_target, label_target

__all__ = [
    "GWCNET_LAYOUT",
    "LAYOUTS",
    "LOSSES",
    "PCWNET_LAYOUT",
    "PSMNET_LAYOUT",
    "HeadLayout",
    "adapter_loss",
    "check_outputs",
    "check_pairing",
    "labels",
    "pair_volumes",
    "residual_loss",
    "volume_loss",
]

AdapterLossName = Literal["midas", "laplacian", "adl", "distill"]
#: The distribution losses of a patched ``main.py`` (``--loss``; ``"smoothl1"`` is upstream's).
LOSSES: tuple[str, ...] = ("midas", "laplacian", "adl", "distill")


@dataclasses.dataclass(frozen=True)
class HeadLayout:
    """The supervised outputs of an upstream network in training mode.

    Attributes:
        name: Repository name.
        returned: Names of the outputs the training forward returns, in order.
        regressed: Names of the outputs with a volume, in the order the forward regresses them.
        weights: Upstream smooth-L1 weight of each returned output (same order as ``returned``).
        residual: Returned outputs without a volume (kept on smooth-L1).
        mask: Upstream training mask: ``"below"`` (``disp < maxdisp``) or ``"open"``
            (``0 < disp < maxdisp``).
    """

    name: str
    returned: tuple[str, ...]
    regressed: tuple[str, ...]
    weights: tuple[float, ...]
    residual: tuple[str, ...] = ()
    mask: Literal["below", "open"] = "open"

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.returned):
            raise ValueError(
                f"weights: expected {len(self.returned)} entries (one per returned output), "
                f"got {len(self.weights)}"
            )
        with_volume = [n for n in self.returned if n not in self.residual]
        if sorted(with_volume) != sorted(self.regressed):
            raise ValueError(
                f"regressed: expected the returned outputs with a volume {with_volume}, "
                f"got {list(self.regressed)}"
            )

    @property
    def volume_outputs(self) -> tuple[str, ...]:
        """Returned outputs that have a volume, in returned order."""
        return tuple(n for n in self.returned if n not in self.residual)

    @property
    def volume_weights(self) -> tuple[float, ...]:
        """Upstream weights of :attr:`volume_outputs`."""
        w = dict(zip(self.returned, self.weights, strict=True))
        return tuple(w[n] for n in self.volume_outputs)

    @property
    def residual_weights(self) -> tuple[float, ...]:
        """Upstream weights of :attr:`residual`."""
        w = dict(zip(self.returned, self.weights, strict=True))
        return tuple(w[n] for n in self.residual)

    @property
    def order(self) -> tuple[int, ...]:
        """Index into the recorded volumes of each entry of :attr:`volume_outputs`."""
        return tuple(self.regressed.index(n) for n in self.volume_outputs)

    def upstream_mask(self, disp: Tensor, maxdisp: int) -> Tensor:
        """The upstream training mask of ``disp`` (``disp < maxdisp``, or also ``disp > 0``)."""
        if self.mask == "below":
            return disp < maxdisp
        return (disp < maxdisp) & (disp > 0)


#: PSMNet (stacked hourglass): pred1, pred2, pred3; weights 0.5 / 0.7 / 1.0; mask disp < maxdisp.
PSMNET_LAYOUT = HeadLayout(
    "psmnet",
    ("pred1", "pred2", "pred3"),
    ("pred1", "pred2", "pred3"),
    (0.5, 0.7, 1.0),
    mask="below",
)
#: GwcNet: pred0..pred3; weights 0.5 / 0.5 / 0.7 / 1.0; mask 0 < disp < maxdisp.
GWCNET_LAYOUT = HeadLayout(
    "gwcnet",
    ("pred0", "pred1", "pred2", "pred3"),
    ("pred0", "pred1", "pred2", "pred3"),
    (0.5, 0.5, 0.7, 1.0),
)
#: PCWNet: regresses pred0, pred1, pred2, pred3, combine but returns
#: [pred0, combine, pred1, pred2, pred3, disp_finetune] with weights 0.5/0.5/0.5/0.7/1.0/1.3;
#: disp_finetune is a residual refinement without a volume.
PCWNET_LAYOUT = HeadLayout(
    "pcwnet",
    ("pred0", "combine", "pred1", "pred2", "pred3", "disp_finetune"),
    ("pred0", "pred1", "pred2", "pred3", "combine"),
    (0.5, 0.5, 0.5, 0.7, 1.0, 1.3),
    residual=("disp_finetune",),
)
LAYOUTS: dict[str, HeadLayout] = {
    "psmnet": PSMNET_LAYOUT,
    "gwcnet": GWCNET_LAYOUT,
    "pcwnet": PCWNET_LAYOUT,
}


def pair_volumes(layout: HeadLayout, recorded: Sequence[Tensor]) -> list[Tensor]:
    """Put the recorded volumes (regression call order) in the order of the returned outputs.

    Args:
        layout: The network's layout.
        recorded: One volume per regression call, as :meth:`VolumeCapture.volumes` gives them.

    Returns:
        The volumes of :attr:`HeadLayout.volume_outputs`, in that order.

    Shape:
        - recorded, output: (B, D, H, W) each
    """
    if len(recorded) != len(layout.regressed):
        raise ValueError(
            f"recorded: expected {len(layout.regressed)} volumes for {layout.name} "
            f"({', '.join(layout.regressed)}), got {len(recorded)}"
        )
    return [recorded[i] for i in layout.order]


def check_outputs(layout: HeadLayout, outputs: Sequence[Tensor]) -> list[Tensor]:
    """The returned disparities of a training forward, checked against ``layout``.

    Raises:
        TypeError: ``outputs`` is not a sequence of tensors.
        ValueError: It does not hold one tensor per :attr:`HeadLayout.returned` output.

    Shape:
        - outputs, output: (B, H, W) or (B, 1, H, W) each
    """
    if isinstance(outputs, Tensor) or not isinstance(outputs, Sequence):
        raise TypeError(
            f"outputs: expected the sequence of {len(layout.returned)} disparities the "
            f"{layout.name} forward returns, got {type(outputs).__name__}"
        )
    if len(outputs) != len(layout.returned):
        raise ValueError(
            f"outputs: expected {len(layout.returned)} outputs ({', '.join(layout.returned)}), "
            f"got {len(outputs)}"
        )
    return [check_tensor(f"outputs[{i}]", o) for i, o in enumerate(outputs)]


def check_pairing(
    layout: HeadLayout, volumes: Sequence[Tensor], outputs: Sequence[Tensor], *, atol: float = 1e-3
) -> None:
    """Check that each paired volume regresses to its returned disparity (one host sync).

    Args:
        layout: The network's layout.
        volumes: Volumes in returned order (:func:`pair_volumes`).
        outputs: The returned disparities.
        atol: Tolerance in disparity bins, relative to D.

    Raises:
        ValueError: A volume whose soft-argmin differs from its output, naming both.
    """
    outs = check_outputs(layout, outputs)
    by_name = dict(zip(layout.returned, outs, strict=True))
    for name, vol in zip(layout.volume_outputs, volumes, strict=True):
        est = soft_argmin(vol.detach(), check_values=False, dtype=torch.float32)
        out = by_name[name].detach().float().reshape(est.shape).to(est.device)
        err = float((est - out).abs().max()) if est.numel() else 0.0
        if err > atol * vol.shape[1]:
            raise ValueError(
                f"volumes: the volume paired with {layout.name} output {name!r} regresses to a "
                f"disparity that differs from it by up to {err:.4g} bins; the head order is wrong"
            )


def labels(
    layout: HeadLayout, disp: Tensor, mask: Tensor | None, num_bins: int
) -> tuple[Tensor, Tensor]:
    """The ground truth and the boolean training mask of a step (the upstream mask when
    ``mask`` is None).

    Shape:
        - disp: (B, H, W) or (B, 1, H, W)
        - mask: (B, H, W) or None
        - output: two (B, H, W)
    """
    disp = check_tensor("disp", disp)
    if disp.dim() == 4 and disp.shape[1] == 1:
        disp = disp[:, 0]
    if mask is None:
        mask = layout.upstream_mask(disp, num_bins)
    mask = check_tensor("mask", mask)
    return disp, mask if mask.dtype == torch.bool else mask.bool()


def volume_loss(
    layout: HeadLayout,
    vols: Sequence[Tensor],
    disp: Tensor,
    mask: Tensor,
    target: Tensor | None,
    *,
    loss: AdapterLossName,
    from_logits: bool,
    preset: str,
    scale: float,
    reduction: Literal["mean", "sum"] = "mean",
    target_module: nn.Module | None = None,
) -> Tensor:
    """The weighted CE of the paired volumes (:func:`pair_volumes` order), reduced over the
    valid pixels (``"mean"``) or summed (``"sum"``, for the per-replica sums).

    ``loss="adl"`` without ``target`` builds ADL's target from ``disp`` here
    (:func:`label_target` with :func:`baseline_target`); ``"adl"`` and ``"distill"`` train
    through :func:`~midas_loss.loss_for_target` of that module (``MixtureLaplacianCE`` with
    the target's ``normalize``, or ``DistributionCE``).

    Shape:
        - vols: (B, D, H, W) each
        - disp, mask: (B, H, W)
        - target: (B, K, 3, H, W) (``"midas"``, ``"adl"``) or (B, D, H, W) (``"distill"``)
        - output: scalar
    """
    if loss == "laplacian":
        return laplacian_ce(
            list(vols), disp, mask, scale=scale, weights=layout.volume_weights,
            from_logits=from_logits, reduction=reduction,
        )
    d = int(vols[0].shape[1])
    module = None if loss == "midas" else baseline_target(loss, target_module, d)
    if target is None and loss == "adl":
        target = label_target(module, disp, d)  # type: ignore[arg-type]
    if target is None:
        what = "the cached mode parameters (B, K, 3, H, W)" if loss == "midas" else "the members' dense target (B, D, H, W)"
        raise ValueError(f"target: loss={loss!r} needs {what}, got None")
    if module is None:
        return mixture_laplacian_ce(
            list(vols), target, disp, mask, weights=layout.volume_weights,
            from_logits=from_logits, preset=preset, reduction=reduction,
        )
    criterion = loss_for_target(
        module, d, weights=layout.volume_weights, from_logits=from_logits, reduction=reduction
    )
    return criterion(list(vols), target, disp, mask)


def residual_loss(
    layout: HeadLayout, outputs: Sequence[Tensor], disp: Tensor, mask: Tensor, total: Tensor
) -> Tensor:
    """``total`` plus the upstream smooth-L1 terms of the volume-less outputs (the mean over
    ``mask``, 0 for an empty mask), in ``total``'s dtype.

    Shape:
        - outputs: (B, H, W) or (B, 1, H, W) each, as :attr:`HeadLayout.returned`
        - disp, mask: (B, H, W)
        - total, output: scalar
    """
    by_name = dict(zip(layout.returned, outputs, strict=True))
    for name, w in zip(layout.residual, layout.residual_weights, strict=True):
        est = by_name[name].reshape(disp.shape).to(total.dtype)
        gt = torch.where(mask, disp.to(total.dtype), est.detach())  # finite off the mask
        per_pixel = F.smooth_l1_loss(est, gt, reduction="none")
        term = torch.where(mask, per_pixel, torch.zeros_like(per_pixel)).sum()
        total = total + w * term / mask.sum().clamp_min(1).to(total.dtype)
    return total


def adapter_loss(
    layout: HeadLayout,
    volumes: Sequence[Tensor],
    outputs: Sequence[Tensor],
    disp: Tensor,
    mask: Tensor | None = None,
    target: Tensor | None = None,
    *,
    loss: AdapterLossName = "midas",
    from_logits: bool = False,
    preset: str = "paper",
    scale: float = 0.8,
    residual: bool = True,
    target_module: nn.Module | None = None,
) -> Tensor:
    """The distribution loss of an upstream network's training step.

    ``sum_h w_h CE(volume_h, target) + sum_r w_r smooth_l1(output_r[mask], disp[mask])`` with
    the upstream weights ``w`` (:attr:`HeadLayout.weights`), the CE of
    :func:`~midas_loss.losses.mixture_laplacian_ce` (``loss="midas"``, ``target`` the mode
    parameters), :func:`~midas_loss.losses.laplacian_ce` (``loss="laplacian"``, uni-modal
    around ``disp`` with scale ``scale``), ``MixtureLaplacianCE(normalize=False)`` on ADL's
    target (``loss="adl"``, built from ``disp`` when ``target`` is None) or
    :class:`~midas_loss.DistributionCE` on a dense target (``loss="distill"``), averaged over
    the valid pixels (``mask`` and the loss's own rule ``0 < disp < D``), and the residual
    outputs (PCWNet's ``disp_finetune``) on the upstream smooth-L1 (the mean over ``mask``; 0
    instead of upstream's NaN for an empty mask) unless ``residual=False``. No host
    synchronisation.

    Args:
        layout: The network's layout.
        volumes: Probabilities (or logits with ``from_logits``) in regression call order, as
            recorded (:meth:`VolumeCapture.volumes` / :meth:`~VolumeCapture.logits`).
        outputs: The returned disparities (used for the residual terms).
        disp: Ground-truth disparity.
        mask: Upstream training mask (None: :meth:`HeadLayout.upstream_mask` with D).
        target: Mode parameters (``"midas"``; ``"adl"``: None builds them from ``disp``) or
            the dense target (``"distill"``); unused by ``"laplacian"``.
        loss: ``"midas"``, ``"laplacian"``, ``"adl"`` or ``"distill"``.
        from_logits: ``volumes`` are logits.
        preset: Valid-pixel rule of the MIDAS loss (``"paper"`` / ``"official"``).
        scale: Laplace scale of ``loss="laplacian"``.
        residual: Keep the smooth-L1 terms of the volume-less outputs.
        target_module: ``"adl"``/``"distill"``: the target's module (its kind and
            ``normalize`` pick the loss; ``"adl"`` builds the target with it); None:
            ``ADLTarget(num_bins=D)`` / ``DistillationTarget()``.

    Returns:
        A scalar loss (float32, float64 for float64 input).

    Shape:
        - volumes: (B, D, H, W) each
        - outputs: (B, H, W) or (B, 1, H, W) each
        - disp, mask: (B, H, W)
        - target: (B, K, 3, H, W) or, for ``"distill"``, (B, D, H, W)
    """
    check_choice("loss", loss, LOSSES)
    check_number("scale", scale, minimum=0.0, strict_min=True)
    outs = check_outputs(layout, outputs)
    vols = pair_volumes(layout, volumes)
    disp, mask = labels(layout, disp, mask, vols[0].shape[1])
    total = volume_loss(
        layout, vols, disp, mask, target, loss=loss, from_logits=from_logits, preset=preset,
        scale=scale, target_module=target_module,
    )
    return residual_loss(layout, outs, disp, mask, total) if residual else total
