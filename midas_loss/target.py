"""MIDAS ground-truth construction: ensemble volumes + label -> mixture-of-Laplacians parameters."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .clustering import _cluster_torch, cluster_modes, cluster_options, stack_row_parts
from .core.checks import (
    check_choice,
    check_disparity,
    check_member_values,
    check_members,
    check_number,
    check_optional_int,
)
from .kernels.runtime import BACKENDS, Backend, use_numba
from .modes import _chunk_modes, _row_chunks, find_modes
from .official import (
    RELEASE_LABEL_REPEATS,
    RELEASE_ROUNDS,
    official_target,
)
from .presets import PRESETS, Preset

__all__ = ["DEFAULT_MAX_MODES", "MidasTarget", "midas_target"]

#: Default cap on the modes kept per member and pixel: none (the paper's Algorithm 1 runs until
#: the remaining peak is <= eps). Chosen by measurement: no cap up to 16 keeps the rendered
#: target within 1e-3 (mean L1) of the uncapped one, neither on synthetic noisy volumes
#: (``benchmarks/max_modes_study.py``) nor on trained toy ensembles
#: (``benchmarks/max_modes_toy.py``: mean L1 0.45 at a cap of 8, 0.16 at 16), because every
#: extra one-bin tail mode that joins a cluster changes the cluster's mean w and b. A cap is
#: therefore a change of method, not an approximation; pass ``max_modes=K`` deliberately.
DEFAULT_MAX_MODES: int | None = None

#: The arguments of each preset that shape the target (and so go into :attr:`MidasTarget.hparams`),
#: besides ``preset``; every other argument must keep its default.
_COMMON = ("eps", "radius", "min_pts", "label_weight", "label_scale")
_PRESET_ARGS: dict[str, tuple[str, ...]] = {
    "paper": (*_COMMON, "sigma", "max_modes", "max_clusters", "drop_noise"),
    "official": (*_COMMON, "split_rounds", "cluster_rounds", "label_repeats"),
}
#: Defaults of the arguments that only one preset uses.
_ONLY_DEFAULTS: dict[str, Any] = {
    "sigma": 1e-3,
    "max_modes": DEFAULT_MAX_MODES,
    "max_clusters": None,
    "drop_noise": True,
    "split_rounds": RELEASE_ROUNDS,
    "cluster_rounds": RELEASE_ROUNDS,
    "label_repeats": RELEASE_LABEL_REPEATS,
}


def _check_preset_args(preset: str, backend: str, args: dict[str, Any]) -> None:
    """Raise if an argument that ``preset`` does not use differs from its default."""
    used = _PRESET_ARGS[preset]
    bad = [f"{k}={v!r}" for k, v in args.items() if k not in used and v != _ONLY_DEFAULTS[k]]
    if bad:
        other = "official" if preset == "paper" else "paper"
        raise ValueError(
            f"preset={preset!r}: expected the defaults of the arguments only preset={other!r} "
            f"uses, got {', '.join(bad)}"
        )


def midas_target(
    member_probs: Sequence[Tensor] | Tensor,
    disp: Tensor,
    *,
    eps: float = 1e-3,
    sigma: float = 1e-3,
    radius: float = 3.0,
    min_pts: int = 2,
    label_weight: float = 1.0,
    label_scale: float = 0.8,
    max_modes: int | None = DEFAULT_MAX_MODES,
    max_clusters: int | None = None,
    drop_noise: bool = True,
    preset: Preset = "paper",
    check_values: bool = True,
    backend: Backend = "auto",
    split_rounds: int = RELEASE_ROUNDS,
    cluster_rounds: int = RELEASE_ROUNDS,
    label_repeats: int = RELEASE_LABEL_REPEATS,
) -> Tensor:
    """Build MIDAS target parameters from an ensemble's probability volumes and the label.

    ``preset="paper"``: each member's modes by Algorithm 1 (:func:`~midas_loss.find_modes`,
    keeping the ``max_modes`` strongest per pixel), then DBSCAN with the label point and
    cluster means (:func:`~midas_loss.cluster_modes`).

    ``preset="official"``: the rules of the authors' release (five extraction rounds per member
    on a precomputed edge map, greedy chain clustering with the label point counted three
    times, five output slots, label cluster mu not reset). ``sigma``, ``max_modes``,
    ``max_clusters`` and ``drop_noise`` do not apply to it (a non-default value raises), nor do ``split_rounds``, ``cluster_rounds`` and ``label_repeats`` to the paper
    preset. The release's training-time correction of slot 0 is
    :func:`~midas_loss.official_label_correction`, applied by the loss.

    Args:
        member_probs: M probability volumes of one shape, or one stacked tensor.
        disp: Ground-truth disparity in bins (the volumes' resolution). Non-finite or
            out-of-range labels give empty targets (masked downstream).
        eps: Algorithm 1's peak threshold.
        sigma: Algorithm 1's descent threshold.
        radius: DBSCAN radius along mu.
        min_pts: DBSCAN minimum neighbourhood size (the point itself included).
        label_weight: Weight of the label point.
        label_scale: Laplace scale of the label point.
        max_modes: Modes kept per member and pixel (``None``: all; exact but slow and large).
        max_clusters: Output slots (``None``: as many as the busiest pixel needs).
        drop_noise: Drop DBSCAN noise (``False``: the ablation without filtering).
        preset: ``"paper"`` or ``"official"``.
        check_values: Validate that the volumes are finite and non-negative (one sync; the
            compiled CPU kernels test them as they read the volumes, even where no label needs
            their modes).
        backend: ``"auto"`` (compiled CPU kernels for float32/float64 CPU tensors when numba is
            installed, else the vectorized torch code), ``"torch"`` or ``"numba"``, for
            :func:`~midas_loss.find_modes` and :func:`~midas_loss.cluster_modes`; where both
            would run compiled (members of one dtype), one fused kernel does both per block of
            pixels, with the same result bit for bit and no tensor of every member's modes
            (:mod:`midas_loss.kernels.target_numba`); with ``preset="official"`` a fused
            kernel of the release's rules (:mod:`midas_loss.kernels.official_numba`), equal to
            the vectorized official code. Results do not depend on it beyond float64 rounding.
        split_rounds: Official preset: extraction rounds (slots) per member (5, the release's).
        cluster_rounds: Official preset: clustering rounds, the output slots (5).
        label_repeats: Official preset: how many times the label point counts (3).

    Raises:
        ValueError: An argument the chosen preset does not use is not at its default.

    Returns:
        Mode parameters (w, mu, b), label cluster in slot 0.

    Shape:
        - member_probs: M x (B, D, H, W) or (M, B, D, H, W)
        - disp: (B, H, W)
        - output: (B, K', 3, H, W)
    """
    check_choice("preset", preset, PRESETS)
    check_choice("backend", backend, BACKENDS)
    only = {k: v for k, v in locals().items() if k in _ONLY_DEFAULTS}
    _check_preset_args(preset, backend, only)
    # The values are checked where the members are first read: by the compiled kernels as they
    # read them, else before the vectorized code (the official preset: in official_target).
    members = check_members("member_probs", member_probs, check_values=False)
    b, d, h, w = members[0].shape
    disp = check_disparity("disp", disp, b, h, w)
    if disp.device != members[0].device:
        raise ValueError(f"disp: expected device {members[0].device} (that of the volumes), got {disp.device}")
    if preset == "official":
        return official_target(
            members,
            disp,
            eps=eps,
            radius=radius,
            min_pts=min_pts,
            label_weight=label_weight,
            label_scale=label_scale,
            split_rounds=split_rounds,
            cluster_rounds=cluster_rounds,
            label_repeats=label_repeats,
            backend=backend,
            check_values=check_values,
        )
    if len({m.dtype for m in members}) == 1:
        # One dtype (else the unfused path promotes the members' modes): the fused kernel when
        # both steps would run compiled, after the checks find_modes and cluster_modes make, in
        # their order.
        check_number("eps", eps, minimum=0.0)
        check_number("sigma", sigma, minimum=0.0)
        max_modes = check_optional_int("max_modes", max_modes, minimum=1)
        if use_numba(backend, *members):
            check_number("radius", radius, minimum=0.0)
            check_number("min_pts", min_pts, minimum=1, integer=True)
            check_number("label_weight", label_weight, minimum=0.0, strict_min=True)
            check_number("label_scale", label_scale, minimum=0.0, strict_min=True)
            max_clusters = check_optional_int("max_clusters", max_clusters, minimum=1)
            if use_numba(backend, disp):
                from .kernels.target_numba import target_numba

                options = cluster_options(radius, min_pts, label_weight, label_scale, max_clusters, drop_noise)
                return target_numba(
                    members, disp, options, eps=eps, sigma=sigma, max_modes=max_modes,
                    check="member_probs" if check_values else None,
                )
    if check_values:
        check_member_values("member_probs", members)
    if len({m.dtype for m in members}) == 1:
        return _torch_target(
            members, disp, eps=eps, sigma=sigma, max_modes=max_modes,
            options=cluster_options(radius, min_pts, label_weight, label_scale, max_clusters, drop_noise),
        )
    modes = [
        find_modes(m, eps=eps, sigma=sigma, max_modes=max_modes, check_values=False, backend=backend)
        for m in members
    ]
    return cluster_modes(
        modes,
        disp,
        d,
        radius=radius,
        min_pts=min_pts,
        label_weight=label_weight,
        label_scale=label_scale,
        max_clusters=max_clusters,
        drop_noise=drop_noise,
        backend=backend,
    )


def _torch_target(
    members: list[Tensor], disp: Tensor, *, eps: float, sigma: float, max_modes: int | None, options: dict
) -> Tensor:
    """The paper target on the vectorized torch code, for validated members of one dtype.

    Row chunks hold every member's rows at once (concatenated along the batch), so a chunk
    costs one pass of Algorithm 1 and one clustering, whatever the number of members: on an
    accelerator a fixed number of launches per chunk (see ``tests/test_device_ops.py``).
    Chunks follow :func:`midas_loss.modes._row_chunks` (the schedule's budget) for the volume,
    then the clustering's own budget for the modes.

    Shape:
        - members: M x (B, D, H, W)
        - disp: (B, H, W)
        - output: (B, K', 3, H, W)
    """
    m = len(members)
    b, d, h, w = members[0].shape
    dt = torch.promote_types(members[0].dtype, torch.float32)
    parts = []
    for r0, r1 in _row_chunks(m * b, d, h, w, members[0].device):
        x = torch.cat([p[:, :, r0:r1] for p in members]) if m > 1 else members[0][:, :, r0:r1]
        modes = _chunk_modes(x, eps, sigma, max_modes)  # (M * B, K, 3, rows, W)
        k = modes.shape[1]
        pts = modes.view(m, b, k, 3, r1 - r0, w).transpose(0, 1).reshape(b, m * k, 3, r1 - r0, w)
        parts.append(_cluster_torch(pts, disp[:, r0:r1], d, options, dt))
    return stack_row_parts(parts, options["max_clusters"], (b, h, w), dt, members[0].device)


class MidasTarget(nn.Module):
    """Module form of :func:`midas_target`: holds the hyper-parameters.

    Args:
        eps: Algorithm 1's peak threshold.
        sigma: Algorithm 1's descent threshold.
        radius: DBSCAN radius along mu.
        min_pts: DBSCAN minimum neighbourhood size.
        label_weight: Weight of the label point.
        label_scale: Laplace scale of the label point.
        max_modes: Modes kept per member and pixel (``None``: all).
        max_clusters: Output slots (``None``: as many as needed).
        drop_noise: Drop DBSCAN noise.
        preset: ``"paper"`` or ``"official"``.
        backend: ``"auto"``, ``"torch"`` or ``"numba"`` (see :func:`midas_target`); not part
            of :attr:`hparams`, since it does not change the target.
        split_rounds: Official preset: extraction rounds per member (5).
        cluster_rounds: Official preset: clustering rounds, the output slots (5).
        label_repeats: Official preset: how many times the label point counts (3).

    Raises:
        ValueError: An argument the chosen preset does not use is not at its default.

    Shape:
        - member_probs: M x (B, D, H, W) or (M, B, D, H, W)
        - disp: (B, H, W)
        - output: (B, K', 3, H, W)

    Example:
        >>> members = [torch.softmax(torch.randn(1, 48, 4, 4), 1) for _ in range(3)]
        >>> disp = torch.full((1, 4, 4), 20.0)
        >>> params = MidasTarget()(members, disp)
        >>> params.shape[2], bool((params[:, 0, 1] == 20.0).all())
        (3, True)
    """

    #: The target family's attributes (:mod:`midas_loss.family`): mode parameters, from the
    #: members' volumes, rendered normalised.
    output_kind = "params"
    uses_members = True
    normalize = True

    def __init__(
        self,
        *,
        eps: float = 1e-3,
        sigma: float = 1e-3,
        radius: float = 3.0,
        min_pts: int = 2,
        label_weight: float = 1.0,
        label_scale: float = 0.8,
        max_modes: int | None = DEFAULT_MAX_MODES,
        max_clusters: int | None = None,
        drop_noise: bool = True,
        preset: Preset = "paper",
        backend: Backend = "auto",
        split_rounds: int = RELEASE_ROUNDS,
        cluster_rounds: int = RELEASE_ROUNDS,
        label_repeats: int = RELEASE_LABEL_REPEATS,
    ) -> None:
        super().__init__()
        check_choice("preset", preset, PRESETS)
        check_choice("backend", backend, BACKENDS)
        check_number("eps", eps, minimum=0.0)
        check_number("sigma", sigma, minimum=0.0)
        check_number("radius", radius, minimum=0.0)
        check_number("min_pts", min_pts, minimum=1, integer=True)
        check_number("label_weight", label_weight, minimum=0.0, strict_min=True)
        check_number("label_scale", label_scale, minimum=0.0, strict_min=True)
        check_optional_int("max_modes", max_modes)
        check_optional_int("max_clusters", max_clusters)
        for name, value in (
            ("split_rounds", split_rounds),
            ("cluster_rounds", cluster_rounds),
            ("label_repeats", label_repeats),
        ):
            check_number(name, value, minimum=1, integer=True)
        only = {k: v for k, v in locals().items() if k in _ONLY_DEFAULTS}
        _check_preset_args(preset, backend, only)
        self.eps = eps
        self.sigma = sigma
        self.radius = radius
        self.min_pts = min_pts
        self.label_weight = label_weight
        self.label_scale = label_scale
        self.max_modes = max_modes
        self.max_clusters = max_clusters
        self.drop_noise = bool(drop_noise)
        self.split_rounds = split_rounds
        self.cluster_rounds = cluster_rounds
        self.label_repeats = label_repeats
        self.preset: Preset = preset
        self.backend: Backend = backend

    @property
    def hparams(self) -> dict[str, Any]:
        """The hyper-parameters that shape the target, as a JSON-serialisable dict (for cache
        metadata): ``preset`` and the arguments that preset uses."""
        return {"preset": self.preset, **{k: getattr(self, k) for k in _PRESET_ARGS[self.preset]}}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.hparams.items())

    @torch.no_grad()
    def forward(
        self, member_probs: Sequence[Tensor] | Tensor, disp: Tensor, *, check_values: bool = True
    ) -> Tensor:
        """See :func:`midas_target` (``check_values=False``: the volumes were checked already)."""
        return midas_target(member_probs, disp, backend=self.backend, check_values=check_values, **self.hparams)
