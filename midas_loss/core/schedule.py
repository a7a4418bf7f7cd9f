"""Which schedule a computation follows: the CPU's, or an accelerator's (internal API).

The vectorized torch code takes one of two schedules. On a CPU it chunks for the caches,
spreads row chunks over worker threads and may choose the compiled numba kernels. On an
accelerator it chunks by the larger device budgets of :mod:`midas_loss.kernels.chunks`, runs
everything on the calling thread and never leaves the torch code.

``MIDAS_SCHEDULE=device`` in the environment, read at every call, makes CPU tensors take the
accelerator's schedule too: the same chunking rule and budgets, no CPU-only loops, no worker
threads, the torch back-end (``backend="auto"`` picks torch; ``backend="numba"`` raises, as it
does for a CUDA tensor). The tests and ``benchmarks/device_table.py`` use it to count, on a
CPU, the ATen operations (each one or more kernel launches) that a GPU would run.
``MIDAS_SCHEDULE=auto`` or unset: the schedule follows the tensor's device.
"""

from __future__ import annotations

import os

import torch

__all__ = ["SCHEDULES", "SCHEDULE_ENV", "device_schedule", "schedule_setting"]

#: The environment variable that selects the schedule.
SCHEDULE_ENV = "MIDAS_SCHEDULE"
#: Its accepted values ("" is the same as "auto").
SCHEDULES: tuple[str, ...] = ("auto", "device")


def schedule_setting() -> str:
    """The value of :data:`SCHEDULE_ENV` ("auto" when unset or empty); raises on other values."""
    value = os.environ.get(SCHEDULE_ENV, "").strip().lower() or "auto"
    if value not in SCHEDULES:
        raise ValueError(
            f"{SCHEDULE_ENV}: expected one of {', '.join(map(repr, SCHEDULES))} (or unset), "
            f"got {os.environ.get(SCHEDULE_ENV)!r}"
        )
    return value


def device_schedule(device: torch.device) -> bool:
    """Whether work on ``device`` follows the accelerator's schedule: any non-CPU device, and
    CPU tensors under ``MIDAS_SCHEDULE=device``."""
    return device.type != "cpu" or schedule_setting() == "device"
