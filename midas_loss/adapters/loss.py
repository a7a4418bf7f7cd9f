"""The loss of a patched training step, read from the capture, one ``DataParallel`` replica at a
time.

``nn.DataParallel`` (what the upstream scripts use) runs one replica per GPU and gathers only the
returned disparities (B, H, W) onto the output device, where upstream computes its smooth-L1.
The MIDAS and Laplacian losses need the probability volumes (B, D, H, W) of every head: gathering
them would put every replica's full-resolution volumes on the first GPU. :class:`AdapterLoss`
instead computes each replica's part where its volumes are (:meth:`VolumeCapture.replicas`): the
replica's rows of the ground truth and the mask are copied to its device, its rows of the cached
target go there straight from the data loader (on the CPU), and the replica returns the sum of its
weighted CE over its valid pixels and their number. The output device receives only those two
scalars per replica; the loss is ``sum of the sums / sum of the counts``, the same mean over the
valid pixels of the whole batch as on one device. The volume-less outputs (PCWNet's
``disp_finetune``) keep the upstream smooth-L1 on the gathered outputs, as upstream computes it.

The count follows the valid-pixel rule of :func:`~midas_loss.losses.mixture_laplacian_ce` (the
training mask, ``0 < disp < D`` and a target with weight for ``preset="paper"``; the release's rule
for ``preset="official"``), of the baselines' losses (``--loss adl``: the same rule on ADL's
target, which each replica builds from its rows of the label; ``--loss distill``: a dense target
with mass) and of :func:`~midas_loss.losses.laplacian_ce` (the mask and ``0 < disp < D``);
tests/test_adapters_replicas.py checks that it equals the single-device mean.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..core.checks import check_choice, check_number
from ..core.dtypes import compute_dtype
from ..core.masks import valid_disparity
from ..kernels.render import mixture_coefficients
from ..mixture import MIN_SCALE
from ..official.loss import official_loss_target
from .baselines import BASELINE_KINDS, baseline_target, label_target
from .heads import (
    LOSSES,
    AdapterLossName,
    HeadLayout,
    adapter_loss,
    check_outputs,
    check_pairing,
    labels,
    pair_volumes,
    residual_loss,
    volume_loss,
)

__all__ = ["AdapterLoss", "replica_loss", "valid_count"]

Replicas = Sequence[tuple[tuple[str, int], Sequence[Tensor]]]


def valid_count(
    vols: Sequence[Tensor],
    disp: Tensor,
    mask: Tensor,
    target: Tensor | None,
    *,
    loss: AdapterLossName,
    preset: str,
) -> Tensor:
    """Number of pixels the loss averages over (see the module docstring), on the volumes'
    device, without gradient.

    Shape:
        - vols: (B, D, H, W) each
        - disp, mask: (B, H, W)
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - output: scalar (int64)
    """
    d = int(vols[0].shape[1])
    with torch.no_grad():
        if loss == "laplacian" or target is None:
            return (mask & valid_disparity(disp, d)).sum()
        cdtype = compute_dtype(*(v.dtype for v in vols), target.dtype)
        if loss == "midas" and preset == "official":
            return (mask & official_loss_target(target, disp, d, MIN_SCALE, cdtype)[1]).sum()
        if target.dim() == 5:
            has_target = mixture_coefficients(target, d, MIN_SCALE, cdtype)[3] > 0
        else:
            has_target = target.to(cdtype).sum(1) > 0
        return (mask & valid_disparity(disp.to(cdtype), d) & has_target).sum()


def replica_loss(
    layout: HeadLayout,
    replicas: Replicas,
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
    """:func:`~midas_loss.adapters.heads.adapter_loss` with each replica's volume terms on its
    own device.

    Args:
        layout: The network's layout.
        replicas: ``[(device key, volumes in regression call order), ...]`` in device order, as
            :meth:`~midas_loss.adapters.capture.VolumeCapture.replicas` gives them; together
            they cover the batch in order (the rows ``DataParallel`` scattered to each).
        outputs: The gathered returned disparities (residual terms).
        disp: Ground truth of the whole batch (any device).
        mask: Training mask of the whole batch (any device).
        target: The target of the whole batch (mode parameters, or dense for
            ``loss="distill"``), best on the CPU: each replica's rows are copied straight to its
            device. ``loss="adl"`` without it: each replica builds ADL's target from its rows of
            the label, on its device.
        loss: As in ``adapter_loss``.
        from_logits: As in ``adapter_loss``.
        preset: As in ``adapter_loss``.
        scale: As in ``adapter_loss``.
        residual: As in ``adapter_loss``.
        target_module: As in ``adapter_loss``.

    Returns:
        The scalar loss on ``disp``'s device: the sum of the replicas' sums over the sum of
        their valid-pixel counts (at least 1), plus the residual terms.

    Raises:
        ValueError: The replicas' batches do not add up to the batch of ``disp``.

    Shape:
        - replicas: (B_r, D, H, W) each, sum of B_r = B
        - outputs: (B, H, W) or (B, 1, H, W) each
        - disp, mask: (B, H, W)
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - output: scalar
    """
    check_choice("loss", loss, LOSSES)
    check_number("scale", scale, minimum=0.0, strict_min=True)
    outs = check_outputs(layout, outputs)
    paired = [pair_volumes(layout, list(recs)) for _, recs in replicas]
    disp, mask = labels(layout, disp, mask, paired[0][0].shape[1])
    sizes = [int(v[0].shape[0]) for v in paired]
    if sum(sizes) != disp.shape[0]:
        raise ValueError(
            f"disp: expected the batch the replicas ran on ({' + '.join(map(str, sizes))} = "
            f"{sum(sizes)} rows), got {disp.shape[0]}"
        )
    home = disp.device
    sums: list[Tensor] = []
    counts: list[Tensor] = []
    start = 0
    for vols, n in zip(paired, sizes, strict=True):
        rows, start = slice(start, start + n), start + n
        dev = vols[0].device
        d_r, m_r = disp[rows].to(dev, non_blocking=True), mask[rows].to(dev, non_blocking=True)
        t_r = target[rows].to(dev, non_blocking=True) if target is not None and loss != "laplacian" else None
        if t_r is None and loss == "adl":  # from the replica's rows of the label, on its device
            d = int(vols[0].shape[1])
            t_r = label_target(baseline_target(loss, target_module, d), d_r, d)
        part = volume_loss(
            layout, vols, d_r, m_r, t_r, loss=loss, from_logits=from_logits, preset=preset,
            scale=scale, reduction="sum", target_module=target_module,
        )
        sums.append(part.to(home))
        counts.append(valid_count(vols, d_r, m_r, t_r, loss=loss, preset=preset).to(home))
    total = torch.stack(sums).sum()
    total = total / torch.stack(counts).sum().clamp_min(1).to(total.dtype)
    return residual_loss(layout, outs, disp, mask, total) if residual else total


class AdapterLoss(nn.Module):
    """Module form of :func:`~midas_loss.adapters.heads.adapter_loss`, reading the volumes from
    a capture; with several ``DataParallel`` replicas recorded, :func:`replica_loss`.

    Args:
        layout: The network's layout (:data:`PSMNET_LAYOUT`, ...).
        capture: The :class:`~midas_loss.adapters.capture.VolumeCapture` of the model.
        loss: ``"midas"``, ``"laplacian"``, ``"adl"`` or ``"distill"``.
        from_logits: Use the captured logits (the capture needs ``logits=True``).
        preset: ``"paper"`` or ``"official"`` (MIDAS loss).
        scale: Laplace scale of ``"laplacian"``.
        residual: Keep smooth-L1 on the volume-less outputs (PCWNet's ``disp_finetune``,
            weight 1.3).
        verify: Check the head pairing on every call (:func:`check_pairing`; one host sync per
            replica).
        target_module: ``"adl"``/``"distill"``: the module of the target (``"adl"`` builds it
            from the label when no target is given); None: the default one (see
            :func:`~midas_loss.adapters.baselines.baseline_target`).

    Shape:
        - outputs: sequence of (B, H, W)
        - disp, mask: (B, H, W)
        - target: (B, K, 3, H, W) or (B, D, H, W) (``"distill"``), on any device (copied to
          each replica's); None for ``"adl"`` builds ADL's target from ``disp``
        - output: scalar
    """

    def __init__(
        self,
        layout: HeadLayout,
        capture: object,
        *,
        loss: AdapterLossName = "midas",
        from_logits: bool = False,
        preset: str = "paper",
        scale: float = 0.8,
        residual: bool = True,
        verify: bool = False,
        target_module: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(layout, HeadLayout):
            raise TypeError(f"layout: expected a HeadLayout, got {type(layout).__name__}")
        self.layout = layout
        self.capture = capture
        self.loss = check_choice("loss", loss, LOSSES)
        self.from_logits = bool(from_logits)
        self.preset = preset
        self.scale = float(check_number("scale", scale, minimum=0.0, strict_min=True))
        self.residual = bool(residual)
        self.verify = bool(verify)
        if target_module is not None:
            if self.loss not in BASELINE_KINDS:
                raise ValueError(
                    f"target_module: only loss='adl' and loss='distill' take one, got loss={self.loss!r}"
                )
            baseline_target(self.loss, target_module, 1)  # refuses a module of another kind now
        self.target_module = target_module

    def forward(
        self,
        outputs: Sequence[Tensor],
        disp: Tensor,
        mask: Tensor | None = None,
        target: Tensor | None = None,
    ) -> Tensor:
        probs = self.capture.replicas()  # type: ignore[attr-defined]
        if self.verify:
            start = 0
            for _, recs in probs:
                rows, start = slice(start, start + recs[0].shape[0]), start + recs[0].shape[0]
                check_pairing(self.layout, pair_volumes(self.layout, recs), [o[rows] for o in outputs])
        parts = self.capture.replicas(logits=True) if self.from_logits else probs  # type: ignore[attr-defined]
        if len(parts) > 1:
            return replica_loss(
                self.layout, parts, outputs, disp, mask, target, loss=self.loss,  # type: ignore[arg-type]
                from_logits=self.from_logits, preset=self.preset, scale=self.scale,
                residual=self.residual, target_module=self.target_module,
            )
        vols = parts[0][1]
        if target is not None and self.loss != "laplacian":
            target = target.to(vols[0].device, non_blocking=True)
        return adapter_loss(
            self.layout, vols, outputs, disp, mask, target, loss=self.loss,  # type: ignore[arg-type]
            from_logits=self.from_logits, preset=self.preset, scale=self.scale,
            residual=self.residual, target_module=self.target_module,
        )

    def extra_repr(self) -> str:
        return (
            f"layout={self.layout.name}, loss={self.loss!r}, from_logits={self.from_logits}, "
            f"preset={self.preset!r}, residual={self.residual}"
        )
