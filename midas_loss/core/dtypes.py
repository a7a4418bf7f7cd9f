"""Which dtypes the computations run in: one rule for floats, one for bin indices."""

from __future__ import annotations

import torch

__all__ = ["compute_dtype", "index_dtype"]


def compute_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """The floating dtype reductions run in: float64 if any input is float64, else float32.

    Half inputs (float16, bfloat16) are computed in float32: their sums over D bins would lose
    the mass of the small bins.
    """
    return torch.float64 if any(dt == torch.float64 for dt in dtypes) else torch.float32


def index_dtype(bound: int) -> torch.dtype:
    """The narrowest signed integer dtype that holds every value in ``[-bound, bound]``.

    Callers pass the largest magnitude their index arithmetic reaches (for example ``D`` for
    bin indices ``-1 .. D``, or ``2 * D`` for the DME's ``2 a - l - r`` lopsidedness test).
    """
    return torch.int16 if bound <= torch.iinfo(torch.int16).max else torch.int32
