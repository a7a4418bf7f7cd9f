"""The official preset's whole target (``preset="official"``): :func:`official_target`.

The release's mode split of every member (:func:`~midas_loss.official.official_find_modes`)
followed by its chain clustering with the label point
(:func:`~midas_loss.official.official_cluster_modes`). On float32/float64 CPU tensors with
numba installed, ``backend="auto"`` runs both in one compiled pass
(:mod:`midas_loss.kernels.official_numba`), which performs the same float operations in the
same order as the vectorized code (tests/test_official_fused.py compares them at atol=0).
On the accelerator's schedule (a GPU, or ``MIDAS_SCHEDULE=device``), members of one dtype are
processed together, per row chunk of :data:`midas_loss.kernels.chunks.OFFICIAL_DEVICE_ELEMENTS`
volume elements: one mode split of all members' pixels side by side, then their clustering
(about 580 operations per chunk; the same results bit for bit).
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
from ..core.dtypes import compute_dtype
from ..core.schedule import device_schedule
from ..kernels import chunks
from ..kernels.runtime import Backend, use_numba
from ._device_clustering import cluster_device
from ._device_modes import split_device, split_tables
from .clustering import (
    RELEASE_LABEL_REPEATS,
    SUM_LEVELS,
    ClusterKnobs,
    cluster_knobs,
    device_cluster_work,
    official_cluster_modes,
    sum_level_power,
)
from .modes import CHUNK_ELEMENTS, RELEASE_ROUNDS, official_find_modes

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
    split_rounds = int(check_number("split_rounds", split_rounds, minimum=1, integer=True))
    knobs = cluster_knobs(
        radius, min_pts, label_weight, label_scale, label_repeats, cluster_rounds, "cluster_rounds"
    )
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
                knobs,
                eps=eps,
                split_rounds=split_rounds,
                sum_level_power=sum_level_power(len(members) * split_rounds + 1),
                check="member_probs" if check_values else None,
            )
    if check_values:
        check_member_values("member_probs", members)
    if len(dtypes) == 1 and device_schedule(members[0].device):
        return _target_device(members, disp, eps, split_rounds, knobs)
    modes = [official_find_modes(m, eps=eps, rounds=split_rounds, check_values=False) for m in members]
    return official_cluster_modes(torch.cat(modes, 1), disp, **knobs._asdict(), check_values=False)


def _target_device(
    members: list[Tensor], disp: Tensor, eps: float, split_rounds: int, knobs: ClusterKnobs
) -> Tensor:
    """:func:`official_target` on the accelerator's schedule, for members of one dtype: per
    row chunk (:data:`midas_loss.kernels.chunks.OFFICIAL_DEVICE_ELEMENTS` volume elements of all
    members), one mode split of every member's pixels side by side, then their clustering.
    The same float operations as the CPU schedule's code, so the same results.

    Shape:
        - members: M x (B, D, H, W)
        - disp: (B, H, W)
        - output: (B, rounds, 3, H, W)
    """
    batch, num_bins, height, width = members[0].shape
    dtype, device = members[0].dtype, members[0].device
    cdtype = compute_dtype(dtype)
    rounds, count = knobs.rounds, len(members)
    num = count * split_rounds
    out = torch.empty(batch, rounds, 3, height, width, dtype=dtype, device=device)
    if out.numel() == 0:
        return out
    per_row = max(count * num_bins, device_cluster_work(num + 1, rounds)) * width
    budget = chunks.budget_for(device, CHUNK_ELEMENTS, chunks.OFFICIAL_DEVICE_ELEMENTS)
    power = sum_level_power(num + 1)
    for bs, rs in chunks.chunk_slices(batch, height, per_row, budget):
        parts = [m[bs, :, rs].transpose(0, 1) for m in members]  # (D, b, rows, W) each
        _, nb, nr, _ = parts[0].shape
        n = nb * nr * width
        table = split_tables(num_bins, count * n, cdtype, device)
        if dtype == cdtype:
            torch.cat(parts, 1, out=table[2].view(num_bins, count * nb, nr, width))
        else:
            table[2].view(num_bins, count * nb, nr, width).copy_(torch.cat(parts, 1))
        del parts
        modes = split_device(table, eps, split_rounds).to(dtype).to(cdtype)  # (R, 3, M n)
        del table
        modes = modes.view(split_rounds, 3, count, n).permute(1, 2, 0, 3)  # points m * R + k
        w, mu, b = modes.reshape(3, num, n).unbind(0)
        label = disp[bs, rs].reshape(-1).to(cdtype)
        res = cluster_device(w, mu, b, label, knobs, power=power, levels=SUM_LEVELS)
        out[bs, :, :, rs] = res.view(rounds, 3, nb, nr, width).permute(2, 0, 1, 3, 4)
    return out
