"""What a patched upstream training script holds: capture, loss and estimator (internal API)."""

from __future__ import annotations

import types
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from ..core.checks import check_choice
from ..estimators import dme
from ..family import target_kind
from ..online import OnlineTarget
from .baselines import ONLINE_LOSSES, baseline_target
from .capture import capture_volumes
from .heads import LOSSES, HeadLayout
from .loss import AdapterLoss
from .online import online_target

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


def _check_builders(loss: str, online: OnlineTarget | None, label: nn.Module | None) -> None:
    """Refuse target builders the loss does not use, or of the wrong kind."""
    if online is not None and not isinstance(online, OnlineTarget):
        raise TypeError(f"online: expected an OnlineTarget, got {type(online).__name__}")
    if online is not None and loss not in ONLINE_LOSSES:
        raise ValueError(
            f"online: only loss='midas' and loss='distill' use an online target, got loss={loss!r}"
        )
    if online is None and loss == "distill":
        raise ValueError(
            "online: loss='distill' needs the OnlineTarget of the members (dense targets are built "
            "in the training step, never cached), got None"
        )
    if online is not None:
        want, kind = ("dense" if loss == "distill" else "params"), target_kind(online.target)
        if kind != want:
            raise ValueError(
                f"online: loss={loss!r} trains on {want} targets, got an OnlineTarget building "
                f"{kind} targets ({type(online.target).__name__})"
            )
    if label is not None:
        if loss != "adl":
            raise ValueError(f"label_target: only loss='adl' builds its target from the label, got loss={loss!r}")
        baseline_target(loss, label, 1)


class TrainingAdapter:
    """What a patched upstream training script holds: the capture, the loss and the estimator.

    Args:
        model: The network as the script uses it (the ``DataParallel`` wrapper if any).
        layout: Its :class:`~midas_loss.adapters.heads.HeadLayout`.
        module, name, kind: Where its regression is looked up (see
            :func:`~midas_loss.adapters.capture.capture_volumes`).
        loss: ``"smoothl1"`` (nothing to do), ``"midas"``, ``"laplacian"``, ``"adl"`` (ADL's
            target built from the label in the loss) or ``"distill"`` (dense targets of the
            members, ``online`` required); see :mod:`~midas_loss.adapters.baselines`.
        estimator: ``"soft_argmin"`` (upstream) or ``"dme"`` for evaluation.
        preset, scale, residual, from_logits, verify: as in
            :class:`~midas_loss.adapters.loss.AdapterLoss`.
        online: ``--midas-online``: the target builder of the training step (``loss="midas"``
            with a parameter target, ``loss="distill"`` with a dense one; see
            :mod:`~midas_loss.adapters.online`); None reads cached targets (``"midas"``).
        label_target: ``loss="adl"``: the module building the target from the label (None:
            ``ADLTarget(num_bins=D)``, the release's settings).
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
        online: OnlineTarget | None = None,
        label_target: nn.Module | None = None,
    ) -> None:
        check_choice("loss", loss, ("smoothl1", *LOSSES))
        check_choice("estimator", estimator, ESTIMATORS)
        check_network(model, module, name)
        _check_builders(loss, online, label_target)
        self.online = online
        self.label_target = label_target
        self.layout = layout
        self.loss_name = loss
        self.estimator = estimator
        self.capture = capture_volumes(
            model, module, name, kind=kind,  # type: ignore[arg-type]
            when="always" if estimator == "dme" else "grad", logits=from_logits,
        )
        builder = online.target if online is not None and loss == "distill" else label_target
        self.head = (
            AdapterLoss(
                layout, self.capture, loss=loss, from_logits=from_logits,  # type: ignore[arg-type]
                preset=preset, scale=scale, residual=residual, verify=verify,
                target_module=builder,
            )
            if loss != "smoothl1"
            else None
        )

    def target(self, target: Tensor | Mapping[str, Tensor] | None, disp: Tensor) -> Tensor | None:
        """The target of a training step: a cached one as it is; with ``--midas-online``, the one
        the members build now from the dataset's :func:`~midas_loss.adapters.online.online_sample`
        entries (call it before the student's forward: the members' memory is freed before the
        student's activations are held). ``loss="adl"`` needs nothing here: :meth:`loss` builds
        ADL's target from the label (``target`` None).

        Args:
            target: The batch's ``"midas_target"`` entry (PSMNet: its 4th item), or None.
            disp: The label of the crops the student sees, on the training device.

        Returns:
            Online: MIDAS's parameters (B, K, 3, H, W) or, for ``loss="distill"``, the dense
            target (B, D, H, W), on ``disp``'s device; ``target`` itself otherwise.

        Raises:
            ValueError: Online entries without ``--midas-online`` or the other way round.
        """
        if self.online is None:
            if isinstance(target, Mapping):
                raise ValueError(
                    "target: the dataset gave --midas-online entries, but the adapter was set up "
                    "without --midas-online"
                )
            return target
        if not isinstance(target, Mapping):
            raise ValueError(
                "target: --midas-online expects the dataset's entries (uncropped images and crop "
                f"windows), got {type(target).__name__}; create the dataset with midas_online=True"
            )
        return online_target(self.online, target, disp)

    def loss(
        self,
        outputs: Sequence[Tensor],
        disp: Tensor,
        mask: Tensor | None,
        target: Tensor | Mapping[str, Tensor] | None = None,
    ) -> Tensor:
        """The loss of the last forward (then the records are dropped); with several
        ``DataParallel`` replicas, each replica's part on its own device
        (:func:`~midas_loss.adapters.loss.replica_loss`).

        Raises:
            RuntimeError: The adapter was set up with ``loss="smoothl1"``.

        Shape:
            - outputs: sequence of (B, H, W)
            - disp, mask: (B, H, W)
            - target: (B, K, 3, H, W) or, for ``loss="distill"``, (B, D, H, W), best left on
              the CPU (copied to each replica's device); with ``--midas-online`` also the
              dataset's entries (built here when :meth:`target` was not called before the
              forward); ``loss="adl"``: None (each replica builds ADL's target from its rows
              of ``disp``)
            - output: scalar
        """
        if self.head is None:
            raise RuntimeError("loss: this adapter was set up with loss='smoothl1'")
        try:
            if isinstance(target, Mapping):
                target = self.target(target, disp)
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
