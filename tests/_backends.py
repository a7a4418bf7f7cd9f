"""The backends every reference test runs on: the vectorized torch code and, when numba is
installed, the compiled CPU kernels (skipped cleanly without numba)."""

import pytest
import torch

from midas_loss.kernels.runtime import HAVE_NUMBA

#: Skips a test (or, as ``pytestmark``, a module) when numba is not installed.
needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")

BACKENDS = ["torch", pytest.param("numba", marks=needs_numba)]

#: As BACKENDS, plus ``"device"``: the torch code on the accelerator's schedule
#: (``MIDAS_SCHEDULE=device``: its chunking, cummax scans, every member in one pass), the path a
#: GPU runs, and ``"cuda"``: that code on a GPU (skipped without one). Tests take them through
#: :func:`select_backend`.
SCHEDULED_BACKENDS = [
    *BACKENDS, "device",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")),
]


def select_backend(backend: str, monkeypatch: pytest.MonkeyPatch) -> tuple[str, str]:
    """The ``backend=`` argument and the device of the inputs for a ``SCHEDULED_BACKENDS``
    case; ``"device"`` sets the schedule for the test and runs the torch code on the CPU,
    ``"cuda"`` runs the torch code on the GPU."""
    if backend == "device":
        monkeypatch.setenv("MIDAS_SCHEDULE", "device")
        return "torch", "cpu"
    if backend == "cuda":
        return "torch", "cuda"
    return backend, "cpu"
