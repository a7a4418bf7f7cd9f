"""The value rule of the probability volumes inside the compiled kernels (internal API).

:func:`midas_loss.core.checks.check_volume_values` reads a volume once to check that its
values are finite and non-negative. The kernels that read every value anyway (the modes count,
Algorithm 1's blocks, the fused target) test it as they go, per pixel, from two running
values kept across the pixel's bins: the lowest value and the sum. A pixel passes when
``low >= 0`` (no negative value, no -inf) and ``total < inf`` (NaN and +inf propagate to the
sum). Both are updated elementwise across a block's pixels, so the tests vectorize with the
passes they join; one test per pixel at the end. A sum of finite values may overflow (float64
volumes near their largest value): such a pixel is flagged although it is valid, so a flagged
volume is checked again by the checks, which raise the error or find none (then the kernel's
result stands: it is computed as if unchecked).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from torch import Tensor

from ..core.checks import check_member_values, check_volume_values
from .runtime import njit

__all__: list[str] = []  # internal API


@njit(inline="always")
def _lower(low, v):  # pragma: no cover - compiled
    """The running lowest value (a NaN never replaces it; the sum catches NaN)."""
    return v if v < low else low


@njit(inline="always")
def _pixel_ok(low, total):  # pragma: no cover - compiled
    """A pixel's values passed: none negative or -inf, none NaN or +inf (see the module)."""
    return (low >= 0) & (total < np.inf)


@njit(inline="always")
def _block_ok(lines, i, w0, nj, low, total):  # pragma: no cover - compiled
    """Whether the bins of columns ``w0 .. w0 + nj - 1`` of the row copy ``lines[i]`` (D, 1, W)
    pass; ``low`` and ``total`` are scratch of at least ``nj`` entries. For the blocks that need
    no modes (no label in the fused target)."""
    first = lines[i, 0, 0, w0:]  # views: contiguous loads (``w0 + j`` might wrap around)
    for j in range(nj):
        low[j] = first[j]
        total[j] = 0
    for m in range(lines.shape[1]):
        src = lines[i, m, 0, w0:]
        for j in range(nj):
            v = src[j]
            low[j] = _lower(low[j], v)
            total[j] += v
    ok = True
    for j in range(nj):
        ok &= _pixel_ok(low[j], total[j])
    return ok


def _rows_valid(rows: int, check: str | None) -> np.ndarray:
    """The kernels' ``valid`` flags: one per row when checking, else a placeholder."""
    return np.ones(rows if check is not None else 1, dtype=np.bool_)


def _raise_invalid(check: str | None, valid: np.ndarray, volumes: Tensor | Sequence[Tensor]) -> None:
    """Where a kernel flagged a row, check the volumes again and raise the checks' error:
    ``check`` names the argument, one volume or a sequence of members (then the first failing
    member is named ``check[i]``, as :func:`~midas_loss.core.checks.check_members` names it).
    Returns if they find nothing (a flag from an overflowing sum: see the module)."""
    if check is None or bool(valid.all()):
        return
    if isinstance(volumes, Tensor):
        check_volume_values(check, volumes)
    else:
        check_member_values(check, volumes)
