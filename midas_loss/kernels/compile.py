"""Compile the numba kernels ahead of their first call (internal API).

A kernel is compiled on its first call with a new dtype, then cached on disk
(:mod:`.runtime`). :func:`compile_kernels` does that work up front, for instance before a
timed run, or spread over processes: each process compiles a share of the kernels, and every
process then loads all of them from the on-disk cache.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch

from ..core.checks import check_choice
from .runtime import KERNEL_DTYPES, use_numba

__all__ = ["KERNELS", "Kernel", "compile_kernels"]

Kernel = Literal["target", "clusters", "modes", "official", "adl"]
#: The compiled kernels, most expensive to compile first: the fused paper target, the clustering,
#: Algorithm 1 (with the mode count it runs first), the fused official target and ADL's target.
KERNELS: tuple[str, ...] = ("target", "clusters", "modes", "official", "adl")


#: The clustering options of the calls (as :func:`midas_loss.clustering.cluster_options` gives them).
_OPTIONS = {
    "radius": 3.0, "min_pts": 2, "label_weight": 1.0, "label_scale": 0.8, "max_clusters": None, "drop_noise": True,
}


def _call(kernel: str, dtype: torch.dtype) -> None:
    """Call ``kernel`` once on a tiny input of ``dtype`` (every branch's types are those of a
    real call: the wrappers convert their arguments themselves)."""
    probs = torch.full((1, 4, 1, 2), 0.25, dtype=dtype)
    disp = torch.ones(1, 1, 2, dtype=dtype)
    if kernel == "target":
        from .target_numba import target_numba

        target_numba([probs], disp, _OPTIONS, eps=1e-3, sigma=1e-3, max_modes=None)
    elif kernel == "clusters":
        from .cluster_numba import cluster_numba

        pts = torch.tensor([1.0, 1.0, 0.8], dtype=dtype).view(1, 1, 3, 1, 1).expand(1, 1, 3, 1, 2)
        cluster_numba(pts, disp, 4, _OPTIONS)
    elif kernel == "modes":
        from .modes_numba import find_modes_numba

        find_modes_numba(probs, 1e-3, 1e-3, None)
    elif kernel == "adl":
        from .adl_numba import adl_target_numba

        adl_target_numba(disp, 4, window=9, radius=3.0, center_weight=0.8, scale=0.8, top_k=None)
        adl_target_numba(disp, 4, window=9, radius=3.0, center_weight=0.8, scale=0.8, top_k=2)
    else:
        from .official_numba import official_target_numba

        official_target_numba(
            [probs], disp, (3.0, 2, 1.0, 0.8, 3, 2), eps=1e-3, split_rounds=2, sum_level_power=4,
        )


def compile_kernels(
    kernels: Sequence[Kernel] = KERNELS,
    dtypes: Sequence[torch.dtype] = KERNEL_DTYPES,
) -> None:
    """Compile (or load from the on-disk cache) the compiled kernels for ``dtypes`` now.

    Args:
        kernels: Which kernels (names from :data:`KERNELS`).
        dtypes: float32 and/or float64.

    Raises:
        ValueError: If numba is not installed (or broken), or a name or dtype is unknown.
    """
    for name in kernels:
        check_choice("kernels", name, KERNELS)
    for dtype in dtypes:
        if dtype not in KERNEL_DTYPES:
            raise ValueError(f"dtypes: expected float32 or float64, got {dtype}")
        use_numba("numba", torch.empty(0, dtype=dtype))  # raises without numba
    for name in kernels:
        for dtype in dtypes:
            _call(name, dtype)
