"""The backends every reference test runs on: the vectorized torch code and, when numba is
installed, the compiled CPU kernels (skipped cleanly without numba)."""

import pytest

from midas_loss.kernels.runtime import HAVE_NUMBA

#: Skips a test (or, as ``pytestmark``, a module) when numba is not installed.
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")

BACKENDS = ["torch", pytest.param("numba", marks=needs_numba)]

#: As BACKENDS, plus ``"device"``: the torch code on the accelerator's schedule
#: (``MIDAS_SCHEDULE=device``: its chunking, cummax scans, every member in one pass), the path a
#: GPU runs. Tests take it through :func:`select_backend`.
SCHEDULED_BACKENDS = [*BACKENDS, "device"]


def select_backend(backend: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """The ``backend=`` argument for a ``SCHEDULED_BACKENDS`` case; ``"device"`` sets the
    schedule for the test and runs the torch code."""
    if backend == "device":
        monkeypatch.setenv("MIDAS_SCHEDULE", "device")
        return "torch"
    return backend
