"""One-shot device check: agreement with the CPU and timings of the hot paths on one device.

    python benchmarks/device_table.py --device cuda [--sizes 256x512 540x960] [--members 9]
                                      [--max-modes 8] [--loss-batch 4] [--repeat 3]

Meant as the single prepared script of a session that has a GPU for a few minutes (it also runs
on ``--device cpu``). Inputs: ``benchmarks/_volumes.py``'s ensemble (``--members`` correlated
multi-modal float32 volumes (1, 192, H, W) and a label near their main surface). For each size
it prints one row per operation on the device:

* ``read pass``: ``prob.sum(1)`` of one member, the unit of ``x read``;
* ``find_modes K=8`` and ``find_modes all`` on one member;
* ``cluster_modes``: the members' K=8 modes with the label;
* ``MidasTarget()`` and ``preset="official"`` on all members (on a GPU: the vectorized torch
  code, the path generation takes with ``--target-device device``);
* with a device other than the CPU, the same two targets on the CPU (the fused compiled kernels
  with numba, the path of ``--target-device cpu``), on torch's CPU threads;
* the loss (``MixtureLaplacianCE``, forward + backward, batch ``--loss-batch``) and ``dme``.

* with ``--device cpu``: ``MidasTarget(backend="torch")`` on the CPU's schedule and on the
  accelerator's (``MIDAS_SCHEDULE=device``), beside the fused numba kernel (``MidasTarget()``).

Columns: best-of-``--repeat`` time after a warm-up call, the ratio to the read pass, the extra
peak device memory of one call above what was allocated before it (CUDA only), the ATen
operations of one call (each one or more kernel launches on a GPU; counted by
``midas_loss.kernels.launches.OpCounter``) with its host syncs, and the largest absolute
difference from the same operation on the CPU (targets: between the rendered mixtures, since
slot order may differ where two clusters tie). On ``--device cpu`` the rows run under
``MIDAS_SCHEDULE=device`` unless ``--cpu-schedule`` is given, so the counts are what a GPU
would launch.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _volumes import ensemble

from midas_loss import (
    MidasTarget,
    MixtureLaplacianCE,
    cluster_modes,
    dme,
    find_modes,
    render_mixture,
)
from midas_loss.kernels.launches import OpCounter

D = 192


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(fn: Callable[[], object], device: torch.device, repeat: int) -> tuple[float, float]:
    """(best time in ms, extra peak device memory in MB of one call; NaN off CUDA)."""
    fn()
    _sync(device)
    extra = float("nan")
    if device.type == "cuda":
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        _sync(device)
        extra = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times), extra


def count_ops(fn: Callable[[], object]) -> str:
    """ATen operations (and host syncs) of one call of ``fn``."""
    with OpCounter() as ops:
        fn()
    return f"{ops.total}/{ops.syncs}"


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest absolute difference (inf when the shapes differ)."""
    a, b = a.detach().cpu().double(), b.detach().cpu().double()
    if a.shape != b.shape:
        return float("inf")
    return (a - b).abs().max().item() if a.numel() else 0.0


def rendered_diff(params: torch.Tensor, ref: torch.Tensor) -> float:
    """Largest difference between the two targets' rendered distributions over the D bins."""
    return max_diff(render_mixture(params.cpu().float(), D), render_mixture(ref.cpu().float(), D))


def run_size(size: str, dev: torch.device, args: argparse.Namespace) -> None:
    """Agreement and timings at one image size; prints its rows."""
    h, w = map(int, size.split("x"))
    members, disp = ensemble(args.members, 1, D, h, w)
    prob = members[0]
    g_members = [m.to(dev) for m in members]
    g_prob, g_disp = g_members[0], disp.to(dev)
    k = args.max_modes
    rows: list[tuple[str, float, float, str, str]] = []

    def row(name: str, fn: Callable[[], object], agreement: str) -> None:
        t, extra = measure(fn, dev, args.repeat)
        rows.append((name, t, extra, count_ops(fn), agreement))

    row("read pass", lambda: g_prob.sum(1), "")
    row(f"find_modes K={k}", lambda: find_modes(g_prob, max_modes=k, check_values=False),
        f"{max_diff(find_modes(g_prob, max_modes=k), find_modes(prob, max_modes=k)):.1e}")
    row("find_modes all", lambda: find_modes(g_prob, check_values=False),
        f"{max_diff(find_modes(g_prob), find_modes(prob)):.1e}")
    modes = torch.cat([find_modes(m, max_modes=k) for m in g_members], 1)
    row("cluster_modes", lambda: cluster_modes(modes, g_disp, D),
        f"{rendered_diff(cluster_modes(modes, g_disp, D), cluster_modes(modes.cpu(), disp, D)):.1e}")
    for name, target in (("MidasTarget()", MidasTarget()), ("official", MidasTarget(preset="official"))):
        cpu_params = target(members, disp)
        row(name, lambda t=target: t(g_members, g_disp), f"{rendered_diff(target(g_members, g_disp), cpu_params):.1e}")
        if dev.type != "cpu":
            t_cpu, _ = measure(lambda t=target: t(members, disp), torch.device("cpu"), args.repeat)
            rows.append((f"{name} on CPU", t_cpu, float("nan"), "-", f"{torch.get_num_threads()} threads"))
    if dev.type == "cpu":
        torch_target = MidasTarget(backend="torch")
        with _schedule(""):
            fused = MidasTarget(backend="numba")(members, disp)
        for name, value in (("torch, device sched.", "device"), ("torch, CPU schedule", "")):
            with _schedule(value):
                row(name, lambda: torch_target(members, disp),
                    f"{rendered_diff(torch_target(members, disp), fused):.1e}")
        with _schedule(""):
            row("numba fused", lambda: MidasTarget(backend="numba")(members, disp), "0.0e+00")
    params = MidasTarget(max_clusters=4)(g_members, g_disp)
    b = args.loss_batch
    logits = torch.randn(b, D, h, w, device=dev, requires_grad=True)
    params_b = params.expand(b, -1, -1, -1, -1).contiguous()
    disp_b = g_disp.expand(b, -1, -1).contiguous()
    loss_fn = MixtureLaplacianCE(D, from_logits=True)
    cpu_loss = loss_fn(logits.detach().cpu(), params_b.cpu(), disp_b.cpu())
    row(f"loss f+b B={b}", lambda: loss_fn(logits, params_b, disp_b).backward(),
        f"{max_diff(loss_fn(logits, params_b, disp_b), cpu_loss):.1e}")
    row("dme", lambda: dme(g_prob, check_values=False), f"{max_diff(dme(g_prob), dme(prob)):.1e}")
    read = rows[0][1]
    for name, t, extra, ops, agreement in rows:
        mem = f"{extra:8.0f}" if extra == extra else f"{'-':>8}"
        print(f"{size:>9} | {name:<22} | {t:9.1f} | {t / read:7.1f} | {mem} | {ops:>10} | {agreement}", flush=True)


class _schedule:
    """Sets ``MIDAS_SCHEDULE`` inside a ``with`` block ("" unsets it), restoring it after."""

    def __init__(self, value: str) -> None:
        self.value = value

    def __enter__(self) -> None:
        self.old = os.environ.get("MIDAS_SCHEDULE")
        if self.value:
            os.environ["MIDAS_SCHEDULE"] = self.value
        else:
            os.environ.pop("MIDAS_SCHEDULE", None)

    def __exit__(self, *exc: object) -> None:
        if self.old is None:
            os.environ.pop("MIDAS_SCHEDULE", None)
        else:
            os.environ["MIDAS_SCHEDULE"] = self.old


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--sizes", nargs="+", default=["256x512", "540x960"])
    ap.add_argument("--members", type=int, default=9)
    ap.add_argument("--max-modes", type=int, default=8)
    ap.add_argument("--loss-batch", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cpu-schedule", action="store_true", help="with --device cpu: the CPU's schedule, not the device's")
    args = ap.parse_args()
    dev = torch.device(args.device)
    if dev.type == "cpu" and not args.cpu_schedule:
        os.environ["MIDAS_SCHEDULE"] = "device"  # count what a GPU would launch
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    print(f"device {dev} ({name}), torch {torch.__version__}, D={D}, {args.members} float32 members, "
          f"best of {args.repeat}; CPU threads {torch.get_num_threads()}")
    print(f"MIDAS_SCHEDULE={os.environ.get('MIDAS_SCHEDULE', '')!r}")
    print(f"{'size':>9} | {'what':<22} | {'ms':>9} | {'x read':>7} | {'extra MB':>8} | {'ops/syncs':>10} | largest difference from the CPU")
    for size in args.sizes:
        run_size(size, dev, args)


if __name__ == "__main__":
    main()
