"""A/B timings of the target's hot paths: this checkout against another one, in one run.

    python benchmarks/ab_table.py --baseline /path/to/other/checkout [--sizes 128x256 256x512]
                                  [--threads 1] [--rounds 3] [--torch-size 64x128]

For a change that must keep the speed (for example the exact interval sums of 0.1.0.dev1
against the prefix sums before them): each measurement runs in a fresh child process that
imports ``midas_loss`` from one tree (``PYTHONPATH``), with ``OMP_NUM_THREADS`` and torch's
thread count set to ``--threads``. The children alternate between the trees, ``--rounds``
times, and the best time of each (tree, operation, size) is kept, so that the two trees see the
same machine load. Inputs: ``benchmarks/_volumes.py``'s ensemble (9 float32 members, D = 192),
made by this checkout's helper in both children.

Rows: ``find_modes`` (one member, all modes, the compiled kernel), ``MidasTarget()`` (9
members, the fused kernel), and on ``--torch-size`` the vectorized torch code of both
(``backend="torch"``). Columns: the baseline's and this tree's best time in ms, and their ratio
(this / baseline; below 1 is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

_CHILD = r"""
import json, sys, time
sys.path.insert(0, {here!r})
import torch
torch.set_num_threads({threads})
from _volumes import ensemble
from midas_loss import MidasTarget, find_modes
members, disp = ensemble(9, 1, 192, {h}, {w})
op = {op!r}
if op == "find_modes":
    fn = lambda: find_modes(members[0], backend={backend!r})
else:
    target = MidasTarget(backend={backend!r})
    fn = lambda: target(members, disp)
fn()
times = []
for _ in range({repeat}):
    t0 = time.perf_counter(); fn(); times.append(time.perf_counter() - t0)
print(json.dumps(min(times)))
"""


def child(tree: str, op: str, backend: str, h: int, w: int, threads: int, repeat: int) -> float:
    """Best time in seconds of ``repeat`` calls after a warm-up, in a fresh process on ``tree``."""
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS=str(threads))
    code = _CHILD.format(here=HERE, threads=threads, h=h, w=w, op=op, backend=backend, repeat=repeat)
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", required=True, help="another checkout of midas-loss (its root folder)")
    ap.add_argument("--sizes", nargs="+", default=["128x256", "256x512"])
    ap.add_argument("--torch-size", default="64x128")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if not os.path.isdir(os.path.join(args.baseline, "midas_loss")):
        raise SystemExit(f"--baseline: expected a checkout with a midas_loss/ folder, got {args.baseline!r}")
    jobs = [(op, "numba", size) for size in args.sizes for op in ("find_modes", "MidasTarget()")]
    jobs += [(op, "torch", args.torch_size) for op in ("find_modes", "MidasTarget()")]
    trees = {"baseline": os.path.abspath(args.baseline), "this": ROOT}
    best: dict[tuple[str, str, str, str], float] = {}
    for _ in range(args.rounds):
        for op, backend, size in jobs:
            h, w = map(int, size.split("x"))
            for name, tree in trees.items():
                t = child(tree, op, backend, h, w, args.threads, args.repeat)
                key = (name, op, backend, size)
                best[key] = min(best.get(key, float("inf")), t)
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(f"best of {args.rounds} rounds x {args.repeat} calls, trees alternating; baseline {trees['baseline']}")
    print(f"{'size':>9} | {'what':<26} | {'baseline ms':>11} | {'this ms':>9} | {'this/base':>9}")
    for op, backend, size in jobs:
        a, b = best[("baseline", op, backend, size)], best[("this", op, backend, size)]
        print(f"{size:>9} | {op + ' ' + backend:<26} | {1e3 * a:11.1f} | {1e3 * b:9.1f} | {b / a:9.2f}")


if __name__ == "__main__":
    main()
