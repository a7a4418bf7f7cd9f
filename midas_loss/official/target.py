"""The official preset's whole target (``preset="official"``): :func:`official_target`.

The release's mode split of every member (:func:`~midas_loss.official.official_find_modes`)
followed by its chain clustering with the label point
(:func:`~midas_loss.official.official_cluster_modes`). On float32/float64 CPU tensors with
numba installed, ``backend="auto"`` runs both in one compiled pass
(:mod:`midas_loss.kernels.official_numba`), which performs the same float operations in the
same order as the vectorized code (tests/test_official_fused.py compares them at atol=0).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..core.checks import (
    check_disparity,
    check_member_values,
    check_members,
    check_number,
    check_same_device,
)
from ..kernels.runtime import Backend, use_numba
from .clustering import RELEASE_LABEL_REPEATS, official_cluster_modes, sum_level_power
from .modes import RELEASE_ROUNDS, official_find_modes

__all__ = ["official_target"]


def official_target(
    member_probs: Sequence[Tensor] | Tensor,
    disp: Tensor,
    *,
    eps: float = 1e-3,
    radius: float = 3.0,
    min_pts: int = 2,
    label_weight: float = 1.0,
    label_scale: float = 0.8,
    split_rounds: int = RELEASE_ROUNDS,
    cluster_rounds: int = RELEASE_ROUNDS,
    label_repeats: int = RELEASE_LABEL_REPEATS,
    backend: Backend = "auto",
    check_values: bool = True,
) -> Tensor:
    """Official target: every member's release mode split, then the release's clustering.

    The rules are those of :func:`~midas_loss.official.official_find_modes` (``eps``,
    ``split_rounds``) and :func:`~midas_loss.official.official_cluster_modes` (``radius``,
    ``min_pts``, ``label_weight``, ``label_scale``, ``label_repeats``, ``cluster_rounds``).

    Args:
        member_probs: M probability volumes of one shape, or one stacked tensor.
        disp: Label disparity in bins; non-finite labels give empty slots only.
        eps: Threshold of the edge rule and of the empty-mode rule (1e-3).
        radius: Chain radius along mu, inclusive (3).
        min_pts: Smallest point count of a kept chain, label copies included (2).
        label_weight: Weight of the label point (1).
        label_scale: Laplace scale of the label point (0.8).
        split_rounds: Extraction rounds (slots) per member (5).
        cluster_rounds: Clustering rounds, the output slots (5).
        label_repeats: How many times the label point is counted (3).
        backend: ``"auto"`` (the compiled kernel for float32/float64 CPU tensors of one dtype
            when numba is installed, else the vectorized code), ``"torch"`` or ``"numba"``.
            Results do not depend on it.
        check_values: Check that the volumes are finite and non-negative (one sync; the
            compiled CPU kernel tests them as it reads the volumes).

    Raises:
        ValueError: ``backend="numba"`` on inputs the kernel does not take (or without numba),
            or members of different dtypes with ``backend="numba"``.

    Returns:
        Fused mode parameters ``(w, mu, b)``, one slot per clustering round.

    Shape:
        - member_probs: M x (B, D, H, W) or (M, B, D, H, W)
        - disp: (B, H, W)
        - output: (B, cluster_rounds, 3, H, W)
    """
    # The values are checked by the compiled kernel as it reads them, else before the
    # vectorized code.
    members = check_members("member_probs", member_probs, check_values=False)
    batch, _, height, width = members[0].shape
    disp = check_disparity("disp", disp, batch, height, width)
    check_same_device(("member_probs", "disp"), (members[0], disp))
    eps = float(check_number("eps", eps, minimum=0.0))
    radius = float(check_number("radius", radius, minimum=0.0))
    min_pts = int(check_number("min_pts", min_pts, minimum=1, integer=True))
    label_weight = float(check_number("label_weight", label_weight, minimum=0.0, strict_min=True))
    label_scale = float(check_number("label_scale", label_scale, minimum=0.0, strict_min=True))
    split_rounds = int(check_number("split_rounds", split_rounds, minimum=1, integer=True))
    cluster_rounds = int(check_number("cluster_rounds", cluster_rounds, minimum=1, integer=True))
    label_repeats = int(check_number("label_repeats", label_repeats, minimum=1, integer=True))
    dtypes = {m.dtype for m in members}
    if use_numba(backend, *members, disp):
        if len(dtypes) > 1:
            if backend == "numba":
                raise ValueError(
                    'backend: "numba" takes members of one dtype, got '
                    f"{sorted(str(d) for d in dtypes)}; use backend=\"torch\" or \"auto\""
                )
        else:
            from ..kernels.official_numba import official_target_numba

            return official_target_numba(
                [m.detach() for m in members],
                disp.detach(),
                eps=eps,
                radius=radius,
                min_pts=min_pts,
                label_weight=label_weight,
                label_scale=label_scale,
                split_rounds=split_rounds,
                cluster_rounds=cluster_rounds,
                label_repeats=label_repeats,
                sum_level_power=sum_level_power(len(members) * split_rounds + 1),
                check="member_probs" if check_values else None,
            )
    if check_values:
        check_member_values("member_probs", members)
    modes = [official_find_modes(m, eps=eps, rounds=split_rounds, check_values=False) for m in members]
    return official_cluster_modes(
        torch.cat(modes, 1),
        disp,
        radius=radius,
        min_pts=min_pts,
        label_weight=label_weight,
        label_scale=label_scale,
        label_repeats=label_repeats,
        rounds=cluster_rounds,
        check_values=False,
    )
