"""The backends every reference test runs on: the vectorized torch code and, when numba is
installed, the compiled CPU kernels (skipped cleanly without numba)."""

import pytest

from midas_loss.kernels.runtime import HAVE_NUMBA

#: Skips a test (or, as ``pytestmark``, a module) when numba is not installed.
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")

BACKENDS = ["torch", pytest.param("numba", marks=needs_numba)]
