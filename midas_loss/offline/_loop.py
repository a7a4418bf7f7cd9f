"""The generation loop of one rank: members, then targets in order or in CPU workers.

Internal to :mod:`midas_loss.offline` (``generate.py`` drives it). Per image: the members run
on the device (:func:`.stages.run_members`); the target is then built either right away on
the device, written by a background thread (``"device"``), or by a worker process of
:class:`.pipeline.TargetPool` while the members go on with the next image (``"cpu"``).
``"auto"`` measures both on the first image and picks one (:func:`.pipeline.choose_target_device`).
"""

from __future__ import annotations

import copy
import pickle
import sys
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from ..io.filelist import StereoSample
from ._writer import BackgroundWriter, Interval
from .claims import ClaimBook
from .pipeline import (
    Result,
    TargetPool,
    Task,
    WorkerStartError,
    choose_target_device,
    cores_available,
    default_workers,
    overlap_seconds,
    worker_threads,
)
from .stages import WriteSettings, build_target, finish_target, run_members
from .summary import GenerationSummary

__all__ = ["TargetLoop"]


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


class TargetLoop:
    """One rank's share: members on ``dev``, targets where ``target_device`` says.

    Args:
        members: The ensemble, on ``dev``, in eval mode.
        target: The target module, on ``dev``.
        dev: The members' device.
        ws: What building and writing need.
        target_device: ``"auto"``, ``"cpu"`` or ``"device"``.
        target_workers: Worker processes for ``"cpu"`` (``None``: :func:`default_workers`;
            0: build on the CPU in this process, in order).
        max_in_flight: Images out with the workers at most (``None``: twice the workers).
        pad_to: Padding multiple of the members' input.
        cast: Autocast dtype of the members.
        summary: Where the outcome is counted.
        fail: Called with ``(path, error)`` for each failed image (after counting it).
        claims: The run's claims: each image's is released once its outcome is counted.
    """

    def __init__(
        self,
        members: list[nn.Module],
        target: nn.Module,
        dev: torch.device,
        ws: WriteSettings,
        *,
        target_device: str,
        target_workers: int | None,
        max_in_flight: int | None,
        pad_to: int,
        cast: torch.dtype | None,
        summary: GenerationSummary,
        fail: Callable[[str, str], None],
        claims: ClaimBook,
    ) -> None:
        self.members, self.target, self.dev, self.ws = members, target, dev, ws
        self.mode = target_device
        self.on_cpu = dev.type == "cpu"
        self.cores = cores_available()
        self.workers = (
            default_workers(self.cores, self.on_cpu) if target_workers is None else target_workers
        )
        self.max_in_flight = max_in_flight
        self.pad_to, self.cast = pad_to, cast
        self.summary = summary
        self.out = BackgroundWriter(ws, summary, claims, fail)
        self.pool: TargetPool | None = None
        self.cpu_target: nn.Module | None = None
        self.inference: list[Interval] = []
        self.building: list[Interval] = []
        self.paths: dict[int, str] = {}
        self._threads = torch.get_num_threads()
        self._member_threads = self._threads if self.on_cpu else None
        self.images_left = 0  # after the first image, for "auto"
        if self.mode == "cpu":
            self._start_cpu(pool=False)  # the workers: in run, after the loader's

    # ---- choosing and starting
    def _start_cpu(self, *, pool: bool = True) -> None:
        """Build targets on the CPU from now on: in workers, or here when there are none.

        ``pool=False`` checks that the target can go to workers without starting them: the pool
        starts them from a background thread, and a process that forks while another thread
        holds a lock (``tempfile``'s, the import lock, ...) leaves the child with that lock held
        forever. The loader's worker processes are forked from this process when its iteration
        begins, so :meth:`run` starts the pool after that. (``"auto"`` starts it after the first
        image, when the loader's workers run already.)
        """
        self.mode = "cpu"
        per_worker = worker_threads(self.cores, self.workers, self._member_threads)
        if self.workers == 0:
            self.cpu_target = copy.deepcopy(self.target).cpu()
            return
        try:
            pickle.dumps(self.target)
        except Exception as e:
            raise ValueError(
                f"target_device: 'cpu' with workers needs a target that pickles, got "
                f"{type(self.target).__name__} ({type(e).__name__}: {e})"
            ) from e
        if pool:
            inflight = self.max_in_flight or 2 * self.workers
            self.pool = TargetPool(self.target, self.ws, self.workers, per_worker, inflight)

    def _choose(self, vols: list[Tensor], disp: Tensor, inference: float) -> Tensor:
        """``"auto"`` on the first image: time its target on the device (and on the CPU with
        a worker's threads when the device is not the CPU), pick, return the chosen target."""
        t0 = time.monotonic()
        on_dev = build_target(self.target, vols, disp)
        t1 = time.monotonic()
        on_cpu, cpu_seconds = on_dev, None
        if not self.on_cpu and self.workers > 0:
            per_worker = worker_threads(self.cores, self.workers, None)
            cpu_vols = [v.cpu() for v in vols]
            cpu_target = copy.deepcopy(self.target).cpu()
            torch.set_num_threads(per_worker)
            try:
                t2 = time.monotonic()
                on_cpu = build_target(cpu_target, cpu_vols, disp)
                cpu_seconds = time.monotonic() - t2
            finally:
                torch.set_num_threads(self._threads)
        self.building.append((t0, time.monotonic()))
        spare = self.cores - self._threads if self.on_cpu else self.cores
        mode = choose_target_device(
            inference, t1 - t0, cpu_seconds, self.workers, spare, self.images_left
        )
        if mode == "cpu":
            try:
                pickle.dumps(self.target)
            except Exception:
                mode = "device"
        if mode == "cpu":
            self._start_cpu()
            return on_cpu
        self.mode = "device"
        return on_dev

    # ---- one image
    def image(self, index: int, sample: StereoSample, path: str, item: tuple[Any, ...]) -> None:
        """Run one image (``item`` = ``(left, right, disp)``); failures are counted."""
        left, right, disp = item
        self.paths[index] = path
        source = {"left": sample.left, "right": sample.right, "disparity": sample.disparity}
        try:
            pool = self.pool
            t0 = time.monotonic()
            vols, num_bins = run_members(
                self.members, left, right, self.dev, self.pad_to, self.cast, shared=pool is not None
            )
            _sync(self.dev)
            t1 = time.monotonic()
            self.inference.append((t0, t1))
            if pool is not None:
                pool.submit(Task(index, path, vols, disp, num_bins, source))
            else:
                if self.mode == "auto":
                    params = self._choose(vols, disp, t1 - t0)
                else:
                    t2 = time.monotonic()
                    if self.cpu_target is not None:
                        params = build_target(self.cpu_target, [v.cpu() for v in vols], disp)
                    else:
                        params = build_target(self.target, vols, disp)
                    self.building.append((t2, time.monotonic()))
                t3 = time.monotonic()
                stored, stats = finish_target(params, self.ws)
                self.building.append((t3, time.monotonic()))
                self.out.submit(path, stored, num_bins, source, stats)
        except WorkerStartError:
            raise
        except Exception as e:
            self.out.failed(path, f"{type(e).__name__}: {e}")
        self.drain(block=False)

    def drain(self, block: bool) -> None:
        """Count what has finished (everything, waiting, when ``block``)."""
        self.out.drain(block)
        if self.pool is not None:
            for r in self.pool.results(block=block):
                self._result(r)

    def _result(self, r: Result) -> None:
        self.building.append(r.target)
        self.out.writing.append(r.write)
        if r.error is not None or r.stats is None:
            self.out.failed(self.paths[r.index], r.error or "no result")
        else:
            self.out.written(r.nbytes, r.stats, self.paths[r.index])

    # ---- the whole share
    def run(self, loader: Any, todo: list[StereoSample], paths: list[str], bar: Any) -> None:
        """Run every item of ``loader`` (``(j, left, right, disp, error)``), then record the
        stage times in the summary. Workers are stopped on the way out, whatever happens."""
        self.images_left = len(todo) - 1
        ok = False
        try:
            with self.out:
                batches = iter(loader)  # forks the loader's workers (see _start_cpu)
                if self.mode == "cpu" and self.workers > 0 and self.pool is None:
                    self._start_cpu()
                for j, left, right, disp, err in batches:
                    if err is not None:
                        self.out.failed(paths[j], f"RuntimeError: {err}")
                    else:
                        self.image(j, todo[j], paths[j], (left, right, disp))
                    bar.update(1)
                self.drain(block=True)
            ok = True
        finally:
            if self.pool is not None:
                self.summary.peak_in_flight = max(self.summary.peak_in_flight, self.pool.peak)
                self.pool.close(abort=not ok)
            torch.set_num_threads(self._threads)
        s = self.summary
        s.inference_seconds += sum(b - a for a, b in self.inference)
        s.target_seconds += sum(b - a for a, b in self.building)
        s.write_seconds += sum(b - a for a, b in self.out.writing)
        s.overlap_seconds += overlap_seconds(self.inference, self.building + self.out.writing)
        s.target_device = self.mode if self.mode != "auto" else "device"
        s.target_workers = self.workers if self.pool is not None else 0


def print_failure(rank: int) -> Callable[[str, str], None]:
    """The per-image failure line on stderr (every rank prints its own)."""

    def say(path: str, err: str) -> None:
        print(f"[rank {rank}] FAILED {path}: {err}", file=sys.stderr, flush=True)

    return say
