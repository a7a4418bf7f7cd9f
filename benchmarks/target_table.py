"""Time and peak memory of find_modes and cluster_modes; prints a table.

    python benchmarks/target_table.py [--sizes 128x256 256x512 540x960] [--threads 2]
                                      [--backends torch numba]

Each measurement runs in a fresh subprocess; its extra memory is how far the resident size rose
during one call above the resident size just before it (``VmHWM`` reset through
``/proc/self/clear_refs``, the input already allocated). Times are
the best of ``--repeat`` runs. ``read pass`` is ``prob.sum(1)`` on the same volume in the same
process: ratios to it are comparable across machines. One row per size and backend
(``torch``: the vectorized code, ``numba``: the compiled CPU kernels, after a warm-up call
that compiles them); ``vs torch`` is the torch row's time over this row's, per column.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _args import target_parser  # noqa: E402


def _child(
    kind: str, h: int, w: int, d: int, members: int, max_modes: int | None, repeat: int, backend: str
) -> dict:
    import torch

    sys.path.insert(0, HERE)
    from _memory import peak_extra_mib
    from _volumes import ensemble, noisy_volume

    from midas_loss import cluster_modes, find_modes

    def best(fn) -> float:
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    if kind == "find_modes":
        prob = noisy_volume(1, d, h, w)
        input_bytes = prob.numel() * prob.element_size()
        read = best(lambda: prob.sum(1))
        find_modes(prob[:, :, :2], max_modes=max_modes, backend=backend)  # compile / warm up
        out, extra = peak_extra_mib(lambda: find_modes(prob, max_modes=max_modes, check_values=False, backend=backend))
        t = best(lambda: find_modes(prob, max_modes=max_modes, check_values=False, backend=backend))
        return {"time": t, "read": read, "extra_mb": extra, "input_mb": input_bytes / 2**20, "K": out.shape[1]}
    probs, disp = ensemble(members, 1, d, h, w)
    modes = torch.cat([find_modes(p, max_modes=max_modes, check_values=False) for p in probs], 1)
    del probs
    cluster_modes(modes[..., :2, :], disp[:, :2], d, backend=backend)  # compile / warm up
    out, extra = peak_extra_mib(lambda: cluster_modes(modes, disp, d, backend=backend))
    t = best(lambda: cluster_modes(modes, disp, d, backend=backend))
    return {"time": t, "extra_mb": extra, "input_mb": modes.numel() * 4 / 2**20, "K": out.shape[1], "N": modes.shape[1]}


def run(kind: str, h: int, w: int, args, max_modes: int | None, backend: str) -> dict:
    spec = [kind, h, w, args.bins, args.members, max_modes, args.repeat, backend]
    cmd = [sys.executable, __file__, "--child", json.dumps(spec)]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = target_parser(__doc__, repeat=3)
    ap.add_argument("--backends", nargs="+", default=["torch", "numba"], choices=["torch", "numba"])
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(*json.loads(args.child))))
        return
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(f"D={args.bins}, threads={args.threads}, members={args.members}, best of {args.repeat}")
    print(
        f"{'size':>9} | {'backend':>7} | {'read pass':>9} | {'find_modes K=' + str(args.max_modes):>16} | "
        f"{'x read':>6} | {'extra mem / input':>17} | {'find_modes all':>14} | {'x read':>6} | {'K all':>5} | "
        f"{'cluster ' + str(args.members) + ' members':>18} | {'cluster extra':>13} | {'vs torch':>17}"
    )
    for size in args.sizes:
        h, w = map(int, size.split("x"))
        base = None
        for backend in args.backends:
            fm = run("find_modes", h, w, args, args.max_modes, backend)
            full = run("find_modes", h, w, args, None, backend)
            cl = run("cluster", h, w, args, args.max_modes, backend)
            times = (fm["time"], full["time"], cl["time"])
            if backend == "torch":
                base = times
            speedup = "/".join(f"{b / t:.1f}" for b, t in zip(base, times, strict=True)) if base else "-"
            print(
                f"{size:>9} | {backend:>7} | {fm['read'] * 1e3:7.1f}ms | {fm['time'] * 1e3:14.1f}ms | "
                f"{fm['time'] / fm['read']:6.1f} | {fm['extra_mb']:7.1f}/{fm['input_mb']:6.1f}MB | "
                f"{full['time'] * 1e3:12.1f}ms | {full['time'] / full['read']:6.1f} | {full['K']:5d} | "
                f"{cl['time'] * 1e3:16.1f}ms | {cl['extra_mb']:10.1f}MB | {speedup:>17}"
            )

if __name__ == "__main__":
    main()
