"""First compilation of the numba kernels: seconds per kernel and dtype, in fresh processes.

    python benchmarks/compile_table.py [--split serial dtype kernel]

Each row runs ``midas_loss.kernels.compile_kernels`` in child processes that start with an
empty ``NUMBA_CACHE_DIR`` of their own run (one torch thread each), so nothing comes from an
earlier compilation. ``--split`` chooses how the work is shared:

* ``serial``: one process compiles every kernel for float32, then for float64 (what one
  process does on its first calls);
* ``dtype``: two processes side by side, one per dtype (how the test suite's two pytest-xdist
  workers share it, ``tests/conftest.py``);
* ``kernel``: two processes side by side, the fused paper target in one and the other kernels
  in the other (the earlier split).

The columns are each child's seconds per kernel (in ``KERNELS`` order) and its total, and the
wall time of the row (the slowest child for the side-by-side splits). On a shared machine the
numbers move by about 10 %; compare rows of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, sys, time, torch
torch.set_num_threads(1)
from midas_loss.kernels.compile import compile_kernels
out = []
for kernel, dtype in json.loads(sys.argv[1]):
    t0 = time.perf_counter()
    compile_kernels([kernel], [getattr(torch, dtype)])
    out.append([kernel, dtype, time.perf_counter() - t0])
print(json.dumps(out))
"""


def _jobs(split: str, kernels: list[str]) -> list[list[tuple[str, str]]]:
    """The (kernel, dtype) lists of the children of one row."""
    if split == "serial":
        return [[(k, d) for d in ("float32", "float64") for k in kernels]]
    if split == "dtype":
        return [[(k, d) for k in kernels] for d in ("float32", "float64")]
    first, rest = kernels[:1], kernels[1:]
    return [[(k, d) for k in part for d in ("float32", "float64")] for part in (first, rest)]


def _row(split: str, kernels: list[str]) -> tuple[float, list[list[list]]]:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, OMP_NUM_THREADS="1")
        t0 = time.perf_counter()
        procs = [
            subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(jobs)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True)
            for jobs in _jobs(split, kernels)
        ]
        results = []
        for p in procs:
            out, _ = p.communicate()
            if p.returncode:
                raise SystemExit(f"a child failed (exit code {p.returncode})")
            results.append(json.loads(out.splitlines()[-1]))
        return time.perf_counter() - t0, results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", nargs="+", choices=("serial", "dtype", "kernel"), default=["serial", "dtype", "kernel"])
    args = ap.parse_args()
    import numba
    import torch

    from midas_loss.kernels.compile import KERNELS

    kernels = list(KERNELS)
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line("one torch thread per child"))
    print(f"torch {torch.__version__}, numba {numba.__version__}")
    print(f"{'split':8} {'child':>18}  " + "  ".join(f"{k:>8}" for k in kernels) + f"  {'total':>7}  {'row wall':>8}")
    for split in args.split:
        wall, children = _row(split, kernels)
        for i, res in enumerate(children):
            per: dict[str, float] = {}
            dtypes = sorted({d for _, d, _ in res})
            for k, _, s in res:
                per[k] = per.get(k, 0.0) + s
            cells = "  ".join(f"{per[k]:8.1f}" if k in per else f"{'-':>8}" for k in kernels)
            total = sum(s for _, _, s in res)
            print(f"{split if i == 0 else '':8} {'+'.join(dtypes):>18}  {cells}  {total:7.1f}  "
                  f"{(f'{wall:8.1f}' if i == 0 else ''):>8}")


if __name__ == "__main__":
    main()
