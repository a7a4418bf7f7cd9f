"""Overlapped target generation: members in this process, targets in CPU worker processes."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn

pytest.importorskip("PIL")
from test_generate import cache_files, make_dataset, write_ensemble

from midas_loss.offline.ensemble import load_ensemble
from midas_loss.offline.generate import generate_targets
from midas_loss.offline.pipeline import (
    START_COST,
    TargetPool,
    WorkerStartError,
    _warm_up,
    choose_target_device,
    overlap_seconds,
    worker_threads,
)
from midas_loss.target import MidasTarget
from midas_loss.toy import (
    PROCEDURAL_TEXTURES,
    SceneConfig,
    TinyStereoNet,
    write_toy_dataset,
)

QUIET = {"progress": False, "log": lambda m: None}

#: A label above this marks a sample whose target fails (see FaultyTarget).
RAISE_ABOVE, DIE_ABOVE = 100.0, 1000.0


class FaultyTarget(MidasTarget):
    """MidasTarget that raises on labels above RAISE_ABOVE and kills its process above
    DIE_ABOVE (in a worker: the worker dies), and optionally sleeps (a slow target)."""

    def __init__(self, delay: float = 0.0, **kw: object) -> None:
        super().__init__(**kw)
        self.delay = delay

    def forward(self, member_probs: list[Tensor], disp: Tensor) -> Tensor:
        top = float(disp[torch.isfinite(disp)].max())
        if top > DIE_ABOVE:
            os._exit(5)
        if top > RAISE_ABOVE:
            raise ValueError("this sample's target fails")
        time.sleep(self.delay)
        return super().forward(member_probs, disp)


class Interrupting(nn.Module):
    """A member that raises KeyboardInterrupt at its ``after``-th call (Ctrl-C mid-run)."""

    def __init__(self, member: nn.Module, after: int) -> None:
        super().__init__()
        self.member, self.after, self.calls = member, after, 0

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        self.calls += 1
        if self.calls >= self.after:
            raise KeyboardInterrupt
        return self.member(left, right)


def toy_members() -> list[nn.Module]:
    return [TinyStereoNet(24, width=8, blocks=1, seed=s) for s in range(2)]


@pytest.fixture(scope="module")
def toy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("toy")
    cfg = SceneConfig(height=24, width=40, disp_range=(2.0, 18.0), textures=PROCEDURAL_TEXTURES)
    return root, write_toy_dataset(root, 5, cfg, occlusion=False)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    root = tmp_path_factory.mktemp("tiny")
    return root, make_dataset(root, n=6), write_ensemble(root)


def _child_pids(pid: int) -> set[int]:
    pids: set[int] = set()
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except FileNotFoundError:  # the process ended since it was listed
        return pids
    for task in tasks:
        try:
            text = (task / "children").read_text()
        except (FileNotFoundError, ProcessLookupError):  # the thread ended since the listing
            continue
        pids.update(int(p) for p in text.split())
    return pids


def children() -> set[int]:
    """Live worker processes of this process, from /proc: its children (all threads) and the
    children of multiprocessing's fork server (the workers fork from it), but neither the
    server nor the resource tracker (one each per interpreter, shared by every pool)."""
    live = set()
    for p in _child_pids(os.getpid()):
        try:
            cmd = Path(f"/proc/{p}/cmdline").read_bytes()
        except OSError:
            continue
        if b"forkserver" in cmd:
            live.update(_child_pids(p))
        elif b"resource_tracker" not in cmd:
            live.add(p)
    return live


def same_files(a: Path, b: Path) -> None:
    fa, fb = cache_files(a), cache_files(b)
    assert fa and [p.relative_to(a) for p in fa] == [p.relative_to(b) for p in fb]
    for x, y in zip(fa, fb, strict=True):
        assert x.read_bytes() == y.read_bytes(), x


@pytest.mark.parametrize("preset", ["paper", "official"])
def test_overlap_writes_the_same_bytes(toy, tmp_path: Path, preset: str) -> None:
    root, lst = toy
    runs = {}
    # A worker process builds whichever target it is handed: one preset is enough for them.
    modes = (("device", None), ("cpu", 1), ("cpu", 0)) if preset == "paper" else (("device", None), ("cpu", 0))
    for mode, workers in modes:
        out = tmp_path / f"{mode}{workers}"
        s = generate_targets(
            lst,
            out,
            toy_members(),
            root=root,
            normalize="unit",
            target={"preset": preset},
            target_device=mode,  # type: ignore[arg-type]
            target_workers=workers,
            **QUIET,
        )
        assert (s.done, s.failed, s.target_device) == (5, [], mode)
        assert s.target_workers == (workers or 0)
        runs[mode, workers] = out
    for run in runs:
        same_files(runs["device", None], runs[run])
    assert not children()


def test_in_flight_is_bounded_and_stage_times_add_up(tiny, tmp_path: Path) -> None:
    root, lst, spec = tiny
    s = generate_targets(
        lst,
        tmp_path / "c",
        spec,
        root=root,
        target=FaultyTarget(delay=0.2),
        target_device="cpu",
        target_workers=1,
        max_in_flight=2,
        **QUIET,
    )
    assert s.done == 6 and not s.failed
    assert s.peak_in_flight == 2  # the slow target keeps the bound reached, never passed
    assert s.inference_seconds > 0 and s.write_seconds > 0
    assert s.target_seconds >= 6 * 0.2
    # how much overlaps depends on scheduling (a worker's start-up can outlast the tiny images'
    # inference): only the bounds are certain
    assert 0 <= s.overlap_seconds <= min(s.inference_seconds, s.target_seconds + s.write_seconds)
    assert "stages: inference" in s.format() and "1 worker(s)" in s.format()
    # the device path reports its stages too (writing overlaps the next image's members)
    d = generate_targets(lst, tmp_path / "d", spec, root=root, target_device="device", **QUIET)
    assert d.target_device == "device" and d.target_workers == 0 and d.peak_in_flight == 0
    assert d.target_seconds > 0 and 0 <= d.overlap_seconds <= d.write_seconds
    same_files(tmp_path / "c", tmp_path / "d")


def test_loader_workers_fork_before_the_target_workers_start(
    tiny, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The pool starts its workers from a background thread; a fork of this process meanwhile
    # (the loader's workers) could copy a lock that thread holds (tempfile's, seen hanging a
    # loader worker forever). So the loader's iteration, which forks, comes first.
    root, lst, spec = tiny
    events: list[str] = []
    loader_iter, pool_init = torch.utils.data.DataLoader.__iter__, TargetPool.__init__

    def record_iter(self, *a, **k):  # type: ignore[no-untyped-def]
        events.append("loader")
        return loader_iter(self, *a, **k)

    def record_init(self, *a, **k):  # type: ignore[no-untyped-def]
        events.append("pool")
        pool_init(self, *a, **k)

    monkeypatch.setattr(torch.utils.data.DataLoader, "__iter__", record_iter)
    monkeypatch.setattr(TargetPool, "__init__", record_init)
    s = generate_targets(
        lst, tmp_path, spec, root=root, target_device="cpu", target_workers=1, workers=1, **QUIET
    )
    assert s.done == 6 and not s.failed
    assert events == ["loader", "pool"]


def test_failures_in_a_worker_are_reported_by_name(tiny, tmp_path: Path) -> None:
    root, lst, spec = tiny
    lines = lst.read_text().splitlines()[1:]
    bad = tmp_path / "list.txt"
    # samples 1 and 3 get labels that make FaultyTarget raise, and kill its process
    from midas_loss.io import read_disparity, write_pfm

    for i, value in ((1, 500.0), (3, 5000.0)):
        dp = root / lines[i].split()[2]
        d = read_disparity(dp)
        d[1, 1] = value
        (root / "bad").mkdir(exist_ok=True)
        write_pfm(root / "bad" / f"bad{i}.pfm", d)
        parts = lines[i].split()
        lines[i] = f"{parts[0]} {parts[1]} bad/bad{i}.pfm"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "c"
    s = generate_targets(
        bad,
        out,
        spec,
        root=root,
        target=FaultyTarget(),
        target_device="cpu",
        target_workers=1,
        **QUIET,
    )
    failed = dict(s.failed)
    assert s.done == 4 and len(failed) == 2
    assert "ValueError: this sample's target fails" in failed[str(out / "bad" / "bad1.npz")]
    assert "died (exit code 5)" in failed[str(out / "bad" / "bad3.npz")]
    names = sorted(p.name for p in cache_files(out))
    assert "bad1.npz" not in names and "bad3.npz" not in names and len(names) == 4
    assert not any(".tmp" in n for n in names)  # no half-written files
    assert not children()


def test_interrupt_leaves_no_worker_processes(tiny, tmp_path: Path) -> None:
    root, lst, spec = tiny
    members = load_ensemble(spec)
    members[0] = Interrupting(members[0], after=4)
    with pytest.raises(KeyboardInterrupt):
        generate_targets(
            lst,
            tmp_path / "c",
            members,
            root=root,
            target=FaultyTarget(delay=0.5),
            target_device="cpu",
            target_workers=2,
            **QUIET,
        )
    assert not children()
    for f in cache_files(tmp_path / "c"):  # whatever was written is complete
        assert f.suffix == ".npz" and f.stat().st_size > 0


def test_workers_that_cannot_start_stop_the_run(
    tiny, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The workers start in a background thread; what stops them is raised where the run
    # first needs them, and it ends the run instead of failing the image.
    def no_processes(self: TargetPool, slot: int | None) -> None:
        raise OSError("no more processes")

    root, lst, spec = tiny
    monkeypatch.setattr(TargetPool, "_start", no_processes)
    with pytest.raises(WorkerStartError, match="could not start: OSError: no more processes"):
        generate_targets(
            lst, tmp_path / "c", spec, root=root, target_device="cpu", target_workers=1, **QUIET
        )
    assert not cache_files(tmp_path / "c") and not children()


def test_warm_up_runs_the_target_once_and_leaves_errors_to_the_images() -> None:
    seen: list[tuple[list[tuple[int, ...]], tuple[int, ...]]] = []

    class Recording(nn.Module):
        def forward(self, vols: list[Tensor], disp: Tensor) -> Tensor:
            seen.append(([tuple(v.shape) for v in vols], tuple(disp.shape)))
            return torch.zeros(1, 1, 3, 1, 2)

    class Refusing(nn.Module):
        def forward(self, vols: list[Tensor], disp: Tensor) -> Tensor:
            raise ValueError("needs three members")

    _warm_up(Recording())
    assert seen == [([(1, 4, 1, 2)], (1, 1, 2))]
    _warm_up(Refusing())  # no error here: the first real image reports it, with its name


def test_bad_overlap_arguments(tiny, tmp_path: Path) -> None:
    root, lst, spec = tiny
    with pytest.raises(ValueError, match="target_device"):
        bad = "gpu"
        generate_targets(lst, tmp_path, spec, root=root, target_device=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="target_workers"):
        generate_targets(lst, tmp_path, spec, root=root, target_workers=-1)
    with pytest.raises(ValueError, match="max_in_flight"):
        generate_targets(lst, tmp_path, spec, root=root, target_workers=3, max_in_flight=2)


def test_auto_rule() -> None:
    many = int(10 * START_COST) + 1
    # members on the CPU: overlap only with a core they leave free, and both stages mattering
    assert choose_target_device(1.0, 1.0, None, 1, 1, many) == "cpu"
    assert choose_target_device(1.0, 1.0, None, 1, 0, many) == "device"  # all cores taken
    assert choose_target_device(1.0, 0.05, None, 1, 1, many) == "device"
    assert choose_target_device(1.0, 1.0, None, 1, 1, 2) == "device"  # start not repaid
    assert choose_target_device(1.0, 1.0, None, 0, 1, many) == "device"
    # members on a GPU: the CPU workers must beat the target on the device
    assert choose_target_device(0.2, 0.5, 1.0, 4, 16, many) == "cpu"
    assert choose_target_device(0.2, 0.05, 4.0, 4, 16, many) == "device"
    # worker threads: the cores the members leave, shared; at least one
    assert worker_threads(2, 1, 2) == 1 and worker_threads(2, 1, 1) == 1
    assert worker_threads(16, 4, None) == 4 and worker_threads(16, 2, 8) == 4


def test_overlap_seconds() -> None:
    assert overlap_seconds([(0, 2), (3, 4)], [(1, 3.5)]) == pytest.approx(1.5)
    assert overlap_seconds([(0, 1)], [(1, 2)]) == 0.0
    assert overlap_seconds([(0, 4)], [(1, 2), (1.5, 3)]) == pytest.approx(2.0)  # union
    assert overlap_seconds([], [(0, 1)]) == 0.0
