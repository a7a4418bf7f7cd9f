"""The volumes' value check (finite, non-negative) on every path that reads them: made by the
checks before the torch code, and by the compiled kernels as they read (then the checks'
message), with the same error either way."""

from __future__ import annotations

import re

import pytest
import torch
from _backends import BACKENDS

from midas_loss import count_modes, find_modes, midas_target

BAD = [float("nan"), float("inf"), -float("inf"), -0.5]


def _volumes(dtype: torch.dtype = torch.float32) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    return [torch.softmax(torch.randn(2, 12, 3, 40, generator=g), 1).to(dtype) for _ in range(3)]


def _message(bad: float, name: str) -> str:
    if bad != bad or abs(bad) == float("inf"):
        return f"{name}: expected finite values, got 1 NaN/inf"
    return f"{name}: expected non-negative probabilities, got minimum {bad}"


CALLS = {
    "find_modes": lambda v, backend: find_modes(v[0], backend=backend),
    "find_modes K=3": lambda v, backend: find_modes(v[0], max_modes=3, backend=backend),
    "count_modes": lambda v, backend: count_modes(v[0], backend=backend),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bad", BAD)
@pytest.mark.parametrize("call", list(CALLS))
def test_one_volume(call: str, bad: float, dtype: torch.dtype, backend: str) -> None:
    for where in [(0, 0, 0, 0), (1, 11, 2, 39), (1, 5, 1, 17)]:  # first, last, inside
        v = _volumes(dtype)
        v[0][where] = bad
        with pytest.raises(ValueError, match=re.escape(_message(bad, "prob"))):
            CALLS[call](v, backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("preset", ["paper", "official"])
@pytest.mark.parametrize("bad", BAD)
def test_members(bad: float, preset: str, backend: str) -> None:
    # The bad value in member 2, in a row whose labels are all invalid (the fused kernel needs
    # no modes there, but checks the row all the same); the first bad member is named.
    v = _volumes()
    disp = torch.full((2, 3, 40), 4.0)
    disp[1, 2] = float("nan")
    v[2][1, 7, 2, 9] = bad
    with pytest.raises(ValueError, match=re.escape(_message(bad, "member_probs[2]"))):
        midas_target(v, disp, preset=preset, backend=backend)
    v[1][0, 0, 0, 0] = bad
    with pytest.raises(ValueError, match=re.escape(_message(bad, "member_probs[1]"))):
        midas_target(torch.stack(v), disp, preset=preset, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_check_values_false_skips_the_check(backend: str) -> None:
    v = _volumes()
    v[0][0, 3, 1, 5] = -0.5
    disp = torch.full((2, 3, 40), 4.0)
    assert find_modes(v[0], check_values=False, backend=backend).shape[1] >= 1
    assert midas_target(v, disp, check_values=False, backend=backend).shape[1] >= 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_overflowing_sums_are_not_errors(backend: str) -> None:
    # Finite float64 values whose sum overflows: the kernels' running sum flags them, the
    # checks find nothing wrong, and the result stands (as the torch code's).
    v = _volumes(torch.float64)
    for m in v:
        m[:, 3:5] = 1e308
    disp = torch.full((2, 3, 40), 4.0)
    assert torch.isinf(v[0].sum(1)).all()
    got = find_modes(v[0], backend=backend)  # no error; NaN where the sums overflow
    torch.testing.assert_close(got, find_modes(v[0], backend="torch"), rtol=0, atol=0, equal_nan=True)
    assert count_modes(v[0], backend=backend).shape == (2, 3, 40)
    for preset in ("paper", "official"):
        midas_target(v, disp, preset=preset, backend=backend)
