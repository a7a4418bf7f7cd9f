"""How worker processes are started (internal API of midas_loss).

Worker processes (generation's target workers, the mini-pipeline's training jobs) start from
:func:`worker_context`. ``fork`` is never used: forking a process whose threads (OpenMP, CUDA)
are running is unsafe. ``spawn`` is safe but starts a fresh interpreter that imports torch
again (seconds per worker). ``forkserver`` forks each worker from a server process started
once per parent process, which has imported torch (and the modules named in ``preload``) and
runs no threads: a worker starts in a fraction of a second.

A forkserver worker inherits the environment of the server, i.e. of the parent process when
the server started (its first worker), not at the time the worker starts.
"""

from __future__ import annotations

from collections.abc import Sequence
from multiprocessing.context import BaseContext

__all__ = ["worker_context"]


def worker_context(preload: Sequence[str] = ()) -> BaseContext:
    """A ``torch.multiprocessing`` context for CPU worker processes: ``"forkserver"`` where
    the platform has it (Linux, macOS), with ``torch`` and ``preload`` imported once in the
    server; else ``"spawn"``.

    Args:
        preload: Modules the workers need (imported in the server before it forks them).
    """
    import torch.multiprocessing as tmp

    if "forkserver" in tmp.get_all_start_methods():
        ctx = tmp.get_context("forkserver")
        ctx.set_forkserver_preload(["torch", *preload])  # takes effect when the server starts
        return ctx
    return tmp.get_context("spawn")
