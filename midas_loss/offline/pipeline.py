"""Overlapping the members with target construction (internal API of :mod:`midas_loss.offline`).

:class:`TargetPool` runs the target and writing stages (:mod:`.stages`) of earlier images in
CPU worker processes while the main process runs the members on the next one:

* the volumes are handed over without a copy: the main process writes the cropped member
  outputs straight into shared memory (``share_memory_``) and ``torch.multiprocessing`` sends
  only their handles;
* at most ``max_in_flight`` images are handed over and not yet written (queued or being
  built): :meth:`TargetPool.submit` waits for a result before going past it, so memory is
  bounded whatever the speed of either side;
* an error while building or writing one image comes back as that image's result (the run
  goes on); a worker that dies fails the image it was on and is replaced;
* workers ignore Ctrl-C and stop when the main process goes away; leaving the ``with`` block
  through an exception terminates and joins them.

:func:`choose_target_device` is the ``target_device="auto"`` rule and :func:`overlap_seconds`
measures how long the stages ran at the same time.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from ..core.processes import worker_context
from .stages import WriteSettings, build_target, finish_target, write_target
from .summary import ImageStats

__all__ = [
    "Result",
    "TargetPool",
    "Task",
    "WorkerStartError",
    "choose_target_device",
    "cores_available",
    "default_workers",
    "overlap_seconds",
    "worker_threads",
]

#: Seconds charged to starting the worker processes (the server's import of torch, unpickling the
#: target) when ``target_device="auto"`` weighs overlapping against running in order.
START_COST = 10.0

#: How often (seconds) an idle worker checks that the main process is alive, and the main
#: process checks that its workers are.
_POLL = 0.2


class WorkerStartError(RuntimeError):
    """The worker processes could not be started: the run stops (it is no image's failure)."""


class Task(NamedTuple):
    """One image handed to a worker.

    Shape:
        - vols: M x (1, D, H, W), CPU, shared memory
        - disp: (H, W)
    """

    index: int
    path: str
    vols: list[Tensor]
    disp: Tensor
    num_bins: int
    source: dict[str, str]


class Result(NamedTuple):
    """A worker's outcome for one image: ``error`` is ``None`` or ``"Type: message"``;
    ``target``/``write`` are ``(start, end)`` on ``time.monotonic``'s clock."""

    index: int
    nbytes: int
    stats: ImageStats | None
    error: str | None
    target: tuple[float, float]
    write: tuple[float, float]


def default_workers(cores: int, members_on_cpu: bool) -> int:
    """``target_workers=None``: one worker when the members share the CPU with it, else one
    per four cores (at most four)."""
    return 1 if members_on_cpu else max(1, min(4, cores // 4))


def worker_threads(cores: int, workers: int, member_threads: int | None) -> int:
    """The torch threads of each target worker.

    Args:
        cores: CPU cores available.
        workers: Target workers.
        member_threads: The members' torch threads when they run on the CPU (they keep
            them: their volumes depend on the thread count, the targets do not), ``None``
            when they run elsewhere.

    Returns:
        The cores the members leave (all of them off the CPU), shared by the workers; at
        least one each.
    """
    spare = cores - member_threads if member_threads is not None else cores
    return max(1, spare // max(workers, 1))


def choose_target_device(
    inference: float,
    on_device: float,
    on_cpu: float | None,
    workers: int,
    spare_cores: int,
    images_left: int,
) -> str:
    """The ``target_device="auto"`` rule, from the first image's stage times.

    Args:
        inference: Seconds of the members on the first image.
        on_device: Seconds of its target on the members' device.
        on_cpu: Seconds of its target on the CPU with a worker's threads; ``None`` when the
            members run on the CPU (then it is ``on_device``).
        workers: The number of target workers that ``"cpu"`` would use.
        spare_cores: CPU cores the members leave free (all of them when the members run
            elsewhere; cores minus the members' torch threads on the CPU).
        images_left: Images still to generate after the first.

    Returns:
        ``"cpu"`` (workers, overlapped) when the predicted saving over ``images_left``
        images exceeds :data:`START_COST`, else ``"device"`` (in order, as without workers).
        In order an image costs ``inference + on_device``. Off the CPU the overlapped cost is
        ``max(inference, on_cpu / workers)``. With the members on the CPU the workers can
        only use the cores the members leave: without a spare core the two stages just
        share the same cores (no saving); with one, at best the smaller stage hides behind
        the larger, counted only when it is at least a tenth of the image's time (less does
        not pay for the hand-over).
    """
    if workers < 1:
        return "device"
    ordered = inference + on_device
    if on_cpu is None:
        small = min(inference, on_device)
        saving = small if spare_cores >= 1 and small >= 0.1 * ordered else 0.0
    else:
        saving = ordered - max(inference, on_cpu / workers)
    return "cpu" if saving * images_left > START_COST else "device"


def _union(intervals: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    merged: list[tuple[float, float]] = []
    for a, b in sorted(i for i in intervals if i[1] > i[0]):
        if merged and a <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged


def overlap_seconds(
    first: Sequence[tuple[float, float]], second: Sequence[tuple[float, float]]
) -> float:
    """How long some interval of ``first`` and some interval of ``second`` ran at once.

    Between 0 and the smaller of the two unions' lengths (so at most the smaller stage's
    total time).
    """
    a, b = _union(first), _union(second)
    i = j = 0
    total = 0.0
    while i < len(a) and j < len(b):
        lo, hi = max(a[i][0], b[j][0]), min(a[i][1], b[j][1])
        total += max(0.0, hi - lo)
        if a[i][1] < b[j][1]:
            i += 1
        else:
            j += 1
    return total


def _warm_up(target: nn.Module) -> None:
    """Run ``target`` once on a one-pixel-row input, so that its first image does not wait for
    the compiled kernels to load from numba's disk cache (about 1 s): the worker does this
    while the main process runs the members on the first image.

    A target this input does not suit (its own rules on the members, say) is left to meet its
    first real image: that is where an error belongs, reported with the image's name.
    """
    vols = [torch.full((1, 4, 1, 2), 0.25)]
    try:
        build_target(target, vols, torch.ones(1, 2))
    except Exception:  # see the docstring: the real image reports it
        pass


def _worker(
    tasks: Any, results: Any, target: nn.Module, ws: WriteSettings, threads: int
) -> None:
    """A worker's loop: build and write each task's target, one result per task."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    torch.set_num_threads(threads)
    _warm_up(target)
    parent = mp.parent_process()
    while True:
        try:
            task = tasks.get(timeout=_POLL)
        except queue_mod.Empty:
            if parent is not None and not parent.is_alive():
                return
            continue
        if task is None:
            return
        t0 = time.monotonic()
        t1 = t0
        try:
            stored, stats = finish_target(build_target(target, task.vols, task.disp), ws)
            t1 = time.monotonic()
            nbytes = write_target(task.path, stored, task.num_bins, task.source, ws)
            out = Result(task.index, nbytes, stats, None, (t0, t1), (t1, time.monotonic()))
        except Exception as e:  # reported for this image; the worker goes on
            err = f"{type(e).__name__}: {e}"
            t2 = time.monotonic()
            t1 = t2 if t1 == t0 else t1  # failed while building: all of it was building
            out = Result(task.index, 0, None, err, (t0, t1), (t1, t2))
        del task
        results.put(out)


class TargetPool:
    """CPU worker processes building and writing targets (see the module docstring).

    Args:
        target: The target module (sent to each worker once; it must pickle).
        ws: The writing settings.
        workers: Number of processes (>= 1).
        threads: Torch threads per worker.
        max_in_flight: Images handed over and not yet finished, at most (>= workers).
    """

    def __init__(
        self,
        target: nn.Module,
        ws: WriteSettings,
        workers: int,
        threads: int,
        max_in_flight: int,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers: expected at least 1, got {workers}")
        if max_in_flight < workers:
            raise ValueError(
                f"max_in_flight: expected at least workers = {workers}, got {max_in_flight}"
            )
        self._ctx = worker_context([__name__])
        self._args = (copy.deepcopy(target).cpu(), ws, threads)
        self.max_in_flight = max_in_flight
        self.peak = 0
        self._results = self._ctx.Queue()
        self._procs: list[Any] = []
        self._queues: list[Any] = []
        self._held: list[list[Task]] = []  # per worker, in its order
        self._done: list[Result] = []
        # The first start waits for the fork server (about 1 s: it imports torch); a thread
        # starts the workers while the caller goes on (with the members on the first image).
        self._start_error: BaseException | None = None
        self._starter: threading.Thread | None = threading.Thread(
            target=self._start_all, args=(workers,), daemon=True
        )
        self._starter.start()

    def _start_all(self, workers: int) -> None:
        try:
            for _ in range(workers):
                self._start(None)
        except BaseException as e:  # raised by the next call that needs the workers
            self._start_error = e

    def _ready(self) -> None:
        """Wait until the workers are started; :class:`WorkerStartError` (again at every later
        call) if they could not be."""
        if self._starter is not None:
            self._starter.join()
            self._starter = None
        if self._start_error is not None:
            raise WorkerStartError(
                f"target workers could not start: {type(self._start_error).__name__}: "
                f"{self._start_error}"
            ) from self._start_error

    @property
    def in_flight(self) -> int:
        """Images handed over and not yet finished."""
        return sum(len(h) for h in self._held)

    def _start(self, slot: int | None) -> None:
        q = self._ctx.Queue()
        p = self._ctx.Process(
            target=_worker, args=(q, self._results, *self._args), daemon=True
        )
        p.start()
        if slot is None:
            self._procs.append(p)
            self._queues.append(q)
            self._held.append([])
        else:
            self._procs[slot], self._queues[slot] = p, q

    def submit(self, task: Task) -> None:
        """Hand one image to the least busy worker, first waiting while ``max_in_flight``
        images are out."""
        self._ready()
        while self.in_flight >= self.max_in_flight:
            self._collect(block=True)
        k = min(range(len(self._held)), key=lambda i: len(self._held[i]))
        self._held[k].append(task)
        self._queues[k].put(task)
        self.peak = max(self.peak, self.in_flight)

    def results(self, block: bool = False) -> Iterator[Result]:
        """The results that came back (all of them, waiting, when ``block``)."""
        self._ready()
        self._collect(block=False)
        while block and self.in_flight:
            self._collect(block=True)
        done, self._done = self._done, []
        yield from done

    def _collect(self, block: bool) -> None:
        """Take the results waiting (at least one when ``block``); replace dead workers."""
        while True:
            try:
                r = self._results.get(timeout=_POLL) if block else self._results.get_nowait()
            except queue_mod.Empty:
                if self._reap() or not block:
                    return
                continue
            for held in self._held:
                for n, t in enumerate(held):
                    if t.index == r.index:
                        del held[n]
                        break
            self._done.append(r)
            block = False

    def _reap(self) -> bool:
        """Fail the image each dead worker was on, restart it with the rest of its queue."""
        reaped = False
        for k, p in enumerate(self._procs):
            if p.is_alive() or not self._held[k]:
                continue
            held, self._held[k] = self._held[k], []
            now = time.monotonic()
            err = f"RuntimeError: target worker process died (exit code {p.exitcode})"
            self._done.append(Result(held[0].index, 0, None, err, (now, now), (now, now)))
            self._queues[k].cancel_join_thread()
            self._start(k)
            for t in held[1:]:
                self._held[k].append(t)
                self._queues[k].put(t)
            reaped = True
        return reaped

    def close(self, abort: bool = False) -> None:
        """Stop the workers (``abort``: at once, dropping what is queued) and join them."""
        if self._starter is not None:  # let their start finish: then each one is stopped
            self._starter.join()
            self._starter = None
        for q, p in zip(self._queues, self._procs, strict=True):
            if abort:
                q.cancel_join_thread()
                if p.is_alive():
                    p.terminate()
            else:
                q.put(None)
        deadline = time.monotonic() + (5.0 if abort else 60.0)
        for p in self._procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()
        if abort:
            self._results.cancel_join_thread()
        self._results.close()
        for q in self._queues:
            q.close()

    def __enter__(self) -> TargetPool:
        return self

    def __exit__(self, kind: object, *rest: object) -> None:
        self.close(abort=kind is not None)


def cores_available() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
