"""The backends every reference test runs on: the vectorized torch code and, when numba is
installed, the compiled CPU kernels (skipped cleanly without numba)."""

import pytest

from midas_loss._numba import HAVE_NUMBA

BACKENDS = [
    "torch",
    pytest.param("numba", marks=pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")),
]
