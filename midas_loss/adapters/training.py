"""What a patched upstream training script holds: capture, loss and estimator (internal API)."""

from __future__ import annotations

import types
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..core.checks import check_choice
from ..estimators import dme
from .capture import capture_volumes
from .heads import HeadLayout
from .loss import AdapterLoss

__all__ = ["ESTIMATORS", "TrainingAdapter", "check_network"]

ESTIMATORS: tuple[str, ...] = ("soft_argmin", "dme")


def check_network(model: nn.Module, module: types.ModuleType, name: str) -> None:
    """Refuse a network whose forward does not run in ``module``, where the regression ``name``
    is captured: its volumes would never be recorded (e.g. PSMNet's ``basic`` network, defined
    in ``models.basic``, with the capture in ``models.stackhourglass``).

    Raises:
        ValueError: The network class (inside a wrapper that holds it as ``.module``, such as
            ``DataParallel`` and ``DistributedDataParallel``) is defined in another module.
    """
    net = model
    while isinstance(getattr(net, "module", None), nn.Module):
        net = net.module  # type: ignore[assignment]
    where = type(net).__module__
    if where != module.__name__:
        raise ValueError(
            f"model: the adapter captures {module.__name__}.{name}, but the network is "
            f"{where}.{type(net).__name__}, whose volumes it would never see; use a network of "
            f"{module.__name__}"
        )


class TrainingAdapter:
    """What a patched upstream training script holds: the capture, the loss and the estimator.

    Args:
        model: The network as the script uses it (the ``DataParallel`` wrapper if any).
        layout: Its :class:`~midas_loss.adapters.heads.HeadLayout`.
        module, name, kind: Where its regression is looked up (see
            :func:`~midas_loss.adapters.capture.capture_volumes`).
        loss: ``"smoothl1"`` (nothing to do), ``"midas"`` or ``"laplacian"``.
        estimator: ``"soft_argmin"`` (upstream) or ``"dme"`` for evaluation.
        preset, scale, residual, from_logits, verify: as in
            :class:`~midas_loss.adapters.loss.AdapterLoss`.
    """

    def __init__(
        self,
        model: nn.Module,
        layout: HeadLayout,
        module: types.ModuleType,
        name: str,
        kind: str,
        *,
        loss: str = "midas",
        estimator: str = "soft_argmin",
        preset: str = "paper",
        scale: float = 0.8,
        residual: bool = True,
        from_logits: bool = False,
        verify: bool = False,
    ) -> None:
        check_choice("loss", loss, ("smoothl1", "midas", "laplacian"))
        check_choice("estimator", estimator, ESTIMATORS)
        check_network(model, module, name)
        self.layout = layout
        self.loss_name = loss
        self.estimator = estimator
        self.capture = capture_volumes(
            model, module, name, kind=kind,  # type: ignore[arg-type]
            when="always" if estimator == "dme" else "grad", logits=from_logits,
        )
        self.head = (
            AdapterLoss(
                layout, self.capture, loss=loss, from_logits=from_logits,  # type: ignore[arg-type]
                preset=preset, scale=scale, residual=residual, verify=verify,
            )
            if loss != "smoothl1"
            else None
        )

    def loss(
        self,
        outputs: Sequence[Tensor],
        disp: Tensor,
        mask: Tensor | None,
        target: Tensor | None = None,
    ) -> Tensor:
        """The loss of the last forward (then the records are dropped); with several
        ``DataParallel`` replicas, each replica's part on its own device
        (:func:`~midas_loss.adapters.loss.replica_loss`).

        Raises:
            RuntimeError: The adapter was set up with ``loss="smoothl1"``.

        Shape:
            - outputs: sequence of (B, H, W)
            - disp, mask: (B, H, W)
            - target: (B, K, 3, H, W), best left on the CPU (copied to each replica's device)
            - output: scalar
        """
        if self.head is None:
            raise RuntimeError("loss: this adapter was set up with loss='smoothl1'")
        try:
            return self.head(outputs, disp, mask, target)
        finally:
            self.capture.clear()

    def estimate(self, disp_est: Tensor) -> Tensor:
        """The final disparity of the last forward from the chosen estimator, shaped like
        ``disp_est`` (the upstream soft-argmin output it replaces). DME runs on each
        ``DataParallel`` replica's last volume on its device; only the disparities are gathered
        (on ``disp_est``'s device).

        Shape:
            - disp_est: (B, H, W) or (B, 1, H, W)
            - output: same as ``disp_est``
        """
        if self.estimator == "soft_argmin":
            return disp_est
        try:  # each replica's last volume on its device; only the disparities are gathered
            parts = [dme(recs[-1], check_values=False) for _, recs in self.capture.replicas()]
        finally:
            self.capture.clear()
        est = torch.cat([p.to(disp_est.device) for p in parts], 0)
        return est.reshape(disp_est.shape).to(disp_est.dtype)

    def remove(self) -> None:
        """Undo the capture."""
        self.capture.remove()
