"""Where the mini-pipeline's work runs (internal API of the toy pipeline).

* the worker side: :func:`init_worker` (per spawned process), :func:`write_shard` (render part
  of the training set) and :func:`run_job` (train and evaluate one network), which report
  progress to the driver through a queue;
* :class:`Runner`: a pool of one-thread worker processes (or this process, for
  ``workers = 1``) that feeds a :class:`~midas_loss.core.progress.Progress` bar;
* the time estimate: :func:`calibrate`, :func:`schedule`, :func:`estimate_seconds` (from
  :mod:`midas_loss.toy.estimate`);
* the target stage: :func:`generate_targets` runs the real ``midas-loss generate`` command line
  (in this process through the entry point its caller hands in, for one worker; else in a
  subprocess, under ``torch.distributed.run`` for several), :func:`num_slots` reads back the
  slots it wrote. The toy does not import :mod:`midas_loss.cli`, which imports the toy.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import io
import os
import queue as queue_mod
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ..core.processes import worker_context
from ..core.progress import Progress
from .config import DemoConfig
from .estimate import calibrate, describe, estimate_seconds, schedule
from .training import evaluate_checkpoint, train

__all__ = [
    "Runner",
    "calibrate",
    "describe",
    "estimate_seconds",
    "generate_targets",
    "init_worker",
    "num_slots",
    "report",
    "run_job",
    "schedule",
    "write_shard",
]

_PACKAGE_PARENT = str(Path(__file__).resolve().parents[2])
_REPORT: Callable[[str, int], None] | None = None


def init_worker(q: Any, threads: int) -> None:
    """Set up a worker: ``threads`` torch threads, progress messages ``(name, n)`` into ``q``."""
    global _REPORT
    torch.set_num_threads(threads)
    _REPORT = lambda name, n: q.put((name, n))  # noqa: E731


def report(name: str, n: int) -> None:
    """Report ``n`` more steps of job ``name`` to the driver (no-op outside a worker)."""
    if _REPORT is not None:
        _REPORT(name, n)


def write_shard(root: str, seeds: list[int], cfg: dict[str, Any], part: str) -> int:
    """Render the toy pairs ``seeds`` (scene settings ``cfg``) under ``root`` with the file list
    ``part``; returns the number of pairs."""
    from .geometry import SceneConfig
    from .scenes import write_toy_dataset

    write_toy_dataset(root, seeds, SceneConfig(**cfg), list_name=part, occlusion=False)
    return len(seeds)


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Train the network of a job (:mod:`midas_loss.toy.training`) and evaluate it.

    Returns:
        ``name``, ``scores``, ``maps`` (see
        :func:`~midas_loss.toy.training.evaluate_checkpoint`), ``train_seconds`` and
        ``eval_seconds``.
    """
    t0 = time.perf_counter()
    train(job, report)
    t1 = time.perf_counter()
    scores, maps = evaluate_checkpoint(job["checkpoint"], job["resolutions"])
    return {
        "name": job["name"],
        "scores": scores,
        "maps": maps,
        "train_seconds": t1 - t0,
        "eval_seconds": time.perf_counter() - t1,
    }


class Runner:
    """Runs jobs in a pool of worker processes (or in this one, for ``workers = 1``).

    Args:
        workers: Processes; 1 runs the jobs here, in order.
        threads: Torch threads per worker.
    """

    def __init__(self, workers: int, threads: int) -> None:
        self.workers = workers
        self.pool: cf.ProcessPoolExecutor | None = None
        self.queue: Any = None
        if workers > 1:
            ctx = worker_context([__name__])
            self.queue = ctx.Queue()
            self.pool = cf.ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=init_worker, initargs=(self.queue, threads)
            )
        else:
            self.queue = queue_mod.Queue()
            self._old_threads = torch.get_num_threads()
            init_worker(self.queue, threads)

    def map(
        self,
        fn: Callable[..., Any],
        args: list[tuple[Any, ...]],
        bar: Progress,
        count: Callable[[Any], int] | None = None,
        done: Callable[[int, Any], None] | None = None,
    ) -> list[Any]:
        """``[fn(*a) for a in args]``; messages on the queue and ``count(result)`` feed the bar,
        and ``done(i, result)`` is called as each call finishes (in the order they finish)."""
        results: list[Any] = [None] * len(args)
        if self.pool is None:
            for i, a in enumerate(args):
                results[i] = fn(*a)
                self._drain(bar)
                if count is not None:
                    bar.update(count(results[i]))
                if done is not None:
                    done(i, results[i])
            return results
        futures = {self.pool.submit(fn, *a): i for i, a in enumerate(args)}
        pending = set(futures)
        while pending:
            finished, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            self._drain(bar)
            for f in finished:
                results[futures[f]] = f.result()
                if count is not None:
                    bar.update(count(results[futures[f]]))
                if done is not None:
                    done(futures[f], results[futures[f]])
        self._drain(bar)
        return results

    def _drain(self, bar: Progress) -> None:
        while True:
            try:
                _name, n = self.queue.get_nowait()
            except queue_mod.Empty:
                return
            bar.update(n)

    def close(self) -> None:
        """Shut the pool down (or restore this process's reporting and threads)."""
        if self.pool is not None:
            self.pool.shutdown()
        else:
            global _REPORT
            _REPORT = None
            torch.set_num_threads(self._old_threads)


def generate_targets(
    cfg: DemoConfig,
    out: Path,
    filelist: Path,
    cache: Path,
    spec: str,
    extra: list[str],
    log: Callable[[str], None],
    generate: Callable[[list[str]], int] | None = None,
) -> float:
    """Build targets with the real command line (``midas-loss generate``).

    With one worker and ``generate`` the command runs in this process (``generate`` on the
    printed arguments, on ``cfg.threads`` threads); with one worker and no ``generate``, in a
    ``python -m midas_loss`` subprocess; with several, in ``torch.distributed.run`` with one
    process per worker.

    Args:
        cfg: The settings (workers, threads, progress).
        out: Working folder of the subprocess (all paths are absolute).
        filelist: The training file list (its folder is the data root).
        cache: Output folder of the targets.
        spec: The ``--ensemble`` specification.
        extra: Further arguments (``["--min-pts", "1"]`` for the unfiltered targets).
        log: Where the command and its output go.
        generate: ``midas-loss generate``'s entry point, called with the arguments after
            ``generate`` (``midas-loss demo`` hands in :func:`midas_loss.cli.generate.main`).

    Returns:
        The seconds it took.

    Raises:
        RuntimeError: The command failed.
    """
    cmd = [sys.executable]
    if cfg.workers > 1:
        cmd += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(cfg.workers)]
    cmd += [
        "-m",
        "midas_loss",
        "generate",
        "--list",
        str(filelist),
        "--root",
        str(filelist.parent),
        "--out",
        str(cache),
        "--ensemble",
        spec,
        "--normalize",
        "unit",
        "--workers",
        "0",
        "--device",
        "cpu",
        "--overwrite",
        *extra,
    ]
    if not cfg.progress:
        cmd.append("--no-progress")
    log("$ " + " ".join(c if " " not in c else repr(c) for c in cmd[1:]))
    t0 = time.perf_counter()
    if cfg.workers > 1 or generate is None:
        env = dict(os.environ)
        env["PYTHONPATH"] = _PACKAGE_PARENT + os.pathsep + env.get("PYTHONPATH", "")
        env["OMP_NUM_THREADS"] = str(cfg.threads)
        env["CUDA_VISIBLE_DEVICES"] = ""
        proc = subprocess.run(
            cmd, env=env, cwd=str(out), stdout=subprocess.PIPE, stderr=None, text=True
        )
        status, printed = proc.returncode, proc.stdout
    else:
        status, printed = _generate_here(generate, cmd[cmd.index("generate") + 1 :], cfg.threads)
    if printed:
        log(printed.rstrip())
    if status != 0:
        raise RuntimeError(f"midas-loss generate failed with exit status {status}: {' '.join(cmd)}")
    return time.perf_counter() - t0


def _generate_here(generate: Callable[[list[str]], int], argv: list[str], threads: int) -> tuple[int, str]:
    """``generate(argv)`` in this process on ``threads`` threads: (exit status, what it printed
    on stdout)."""
    previous = torch.get_num_threads()
    printed = io.StringIO()
    torch.set_num_threads(threads)
    try:
        with contextlib.redirect_stdout(printed):
            try:
                status = generate(argv)
            except SystemExit as exc:  # argparse's errors
                status = exc.code if isinstance(exc.code, int) else 1
    finally:
        torch.set_num_threads(previous)
    return status, printed.getvalue()


def num_slots(cache: Path) -> int:
    """The largest number of slots among the target files under ``cache``."""
    from ..io import read_target_shape

    shapes = [read_target_shape(p)[0] for p in sorted(cache.rglob("*.npz"))]
    if not shapes:
        raise RuntimeError(f"{cache}: no target files were generated")
    return max(shapes)
