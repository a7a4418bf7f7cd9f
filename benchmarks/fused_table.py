"""MidasTarget (paper preset, fused compiled kernel) against the release, the unfused torch path,
``max_modes=8``, the official preset and one read pass of the volumes; prints a table.

    python benchmarks/fused_table.py [--sizes 64x128 128x256 256x512] [--threads 2]
                                     [--release /path/to/MIDAS] [--repeat 3]

Inputs: ``benchmarks/_volumes.py``'s ensemble, 9 correlated multi-modal float32 members
(1, 192, H, W) and a label near their main surface, the same in every child. Each measurement
runs in a fresh child process with ``OMP_NUM_THREADS`` and torch's thread count set to
``--threads`` and ``MALLOC_MMAP_THRESHOLD_=131072`` (freed large buffers leave the process, so
the resident size follows the live memory). Columns:

* ``ms``: best wall-clock time of ``--repeat`` calls after a warm-up call on a small crop (the
  slow rows, release and torch: one call);
* ``cpu ms``: the process CPU time of that call (all threads; less sensitive to other load on
  a shared machine);
* ``extra MB``: how far the resident size rose during one call above the resident size just
  before it (``VmHWM`` reset through ``/proc/self/clear_refs``; inputs resident), Linux only;
* ``x release``: release time / this row's time; ``x read``: this row's time / the read pass's;
  ``x rel cpu`` and ``x rd cpu``: the same ratios of CPU times.

Rows: ``read pass`` (sum over D of every member), ``release`` (the authors' ``mode_split`` on
every member, the label point three times, ``mode_clustering``; only with ``--release``, which
points at a checkout of xxxupeng/MIDAS: only its ``generation.py`` is read, as in
``benchmarks/official_table.py``), ``MidasTarget()`` (fused kernel), ``torch`` (``MidasTarget(
backend="torch")``: find_modes then cluster_modes, vectorized; skipped above
``--torch-max-pixels``), ``max_modes=8`` and ``official`` (``preset="official"``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

KINDS = ("read", "release", "fused", "torch", "max_modes8", "official")
LABELS = {
    "read": "read pass",
    "release": "release",
    "fused": "MidasTarget()",
    "torch": "backend=torch",
    "max_modes8": "max_modes=8",
    "official": "official",
}


def _child(kind: str, h: int, w: int, repeat: int, threads: int, release: str | None) -> dict:
    import torch

    torch.set_num_threads(threads)
    from _memory import peak_extra_mib
    from _volumes import ensemble
    from official_table import release_functions

    from midas_loss import MidasTarget

    members, disp = ensemble(9, 1, 192, h, w)
    if kind == "read":
        fn = lambda: sum(m.sum(1) for m in members)  # noqa: E731
    elif kind == "release":
        rel = release_functions(release)

        def fn():
            pts = torch.cat([rel["mode_split"](m.clone()) for m in members])
            gt = torch.stack((torch.ones_like(disp), disp, torch.ones_like(disp) * 0.8), 1)
            return rel["mode_clustering"](torch.cat((pts, gt.repeat(3, 1, 1, 1))), radius=3, minpts=2)

    else:
        target = {
            "fused": MidasTarget(),
            "torch": MidasTarget(backend="torch"),
            "max_modes8": MidasTarget(max_modes=8),
            "official": MidasTarget(preset="official"),
        }[kind]
        fn = lambda: target(members, disp)  # noqa: E731
        target([m[:, :, :2, :40] for m in members], disp[:, :2, :40])  # warm-up: loads the kernels
    t0, c0 = time.perf_counter(), time.process_time()
    out, extra = peak_extra_mib(fn)
    best, cpu = time.perf_counter() - t0, time.process_time() - c0
    if not isinstance(out, torch.Tensor):
        out = torch.stack(list(out), 1) if isinstance(out, (list, tuple)) else torch.zeros(0)
    out_mb = out.numel() * out.element_size() / 2**20
    for _ in range(repeat - 1 if kind in ("read", "fused", "max_modes8", "official") else 0):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        best, cpu = min(best, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return {"ms": best * 1e3, "cpu": cpu * 1e3, "extra": extra, "out_mb": out_mb, "K": int(out.shape[1]) if out.dim() == 5 else 0}


def _run(kind: str, h: int, w: int, args) -> dict:
    spec = [kind, h, w, args.repeat, args.threads, args.release]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MALLOC_MMAP_THRESHOLD_="131072")
    cmd = [sys.executable, __file__, "--child", json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["64x128", "128x256", "256x512"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--release", default=os.environ.get("MIDAS_RELEASE"))
    ap.add_argument("--torch-max-pixels", type=int, default=64 * 128,
                    help="skip backend=torch above this many pixels (slow, GBs of temporaries)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(*json.loads(args.child))))
        return
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(f"D=192, 9 float32 members, B=1, best of {args.repeat} (release, torch: 1 call)")
    print(f"{'size':>9} | {'what':>14} | {'ms':>10} | {'cpu ms':>10} | {'extra MB':>9} | {'out MB':>7} | {'K':>3} | "
          f"{'x release':>9} | {'x read':>7} | {'x rel cpu':>9} | {'x rd cpu':>7}")
    for size in args.sizes:
        h, w = map(int, size.split("x"))
        res = {}
        for kind in KINDS:
            if kind == "release" and not args.release:
                continue
            if kind == "torch" and h * w > args.torch_max_pixels:
                print(f"{size:>9} | {LABELS[kind]:>14} | skipped: above --torch-max-pixels={args.torch_max_pixels}")
                continue
            r = res[kind] = _run(kind, h, w, args)
            vs_rel = f"{res['release']['ms'] / r['ms']:9.1f}" if "release" in res else f"{'-':>9}"
            vs_rel_cpu = f"{res['release']['cpu'] / r['cpu']:9.1f}" if "release" in res else f"{'-':>9}"
            print(f"{size:>9} | {LABELS[kind]:>14} | {r['ms']:10.1f} | {r['cpu']:10.1f} | {r['extra']:9.1f} | {r['out_mb']:7.1f} | "
                  f"{r['K']:3d} | {vs_rel} | {r['ms'] / res['read']['ms']:7.1f} | {vs_rel_cpu} | "
                  f"{r['cpu'] / res['read']['cpu']:7.1f}", flush=True)


if __name__ == "__main__":
    main()
