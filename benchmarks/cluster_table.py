"""Time and peak memory of cluster_modes, torch code vs compiled numba kernel; prints a table.

    python benchmarks/cluster_table.py [--sizes 128x256 256x512 540x960] [--threads 2]

The modes of ``--members`` ensemble members (``benchmarks/_volumes.py``), at most ``--max-modes``
each, are computed once per size in this process and handed to the children through a
temporary file. Each backend is then measured in a fresh subprocess with ``OMP_NUM_THREADS``
and torch's thread count set to ``--threads`` (the numba kernel runs on as many threads): one
warm-up call (numba: loading the compiled kernel from numba's on-disk cache, or compiling it),
one call under ``peak_extra_mib`` (how far the resident size rose above the resident size just
before the call, the modes already loaded), then the best of ``--repeat`` timed calls. Both
backends must return the same tensor bit for bit (column ``same``, a SHA-1 of the output).
``x release`` divides the authors' released clustering time (one thread,
2-core machine: 2.8 s, 13 s, 69 s) by the numba time; the ratio column is torch / numba within
this run. The header reports the numba kernel's compile time, measured in a child with an
empty numba cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _args import target_parser  # noqa: E402

RELEASE_S = {"128x256": 2.8, "256x512": 13.0, "540x960": 69.0}


def _child(path: str, backend: str, d: int, repeat: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    sys.path.insert(0, HERE)
    from _memory import peak_extra_mib

    from midas_loss import cluster_modes

    data = torch.load(path)
    modes, disp = data["modes"], data["disp"]

    def call():
        return cluster_modes(modes, disp, d, backend=backend)

    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    out, extra = peak_extra_mib(call)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    digest = hashlib.sha1(out.contiguous().numpy().tobytes()).hexdigest()
    return {"time": min(times), "first": first, "extra_mb": extra, "K": out.shape[1], "sha1": digest,
            "out_mb": out.numel() * out.element_size() / 2**20}


def _run(path: str, backend: str, args, env_extra: dict | None = None) -> dict:
    cmd = [sys.executable, __file__, "--child", json.dumps([path, backend, args.bins, args.repeat, args.threads])]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), **(env_extra or {}))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _modes(h: int, w: int, args, path: str) -> tuple[int, float]:
    import torch

    sys.path.insert(0, HERE)
    from _volumes import ensemble

    from midas_loss import find_modes

    probs, disp = ensemble(args.members, 1, args.bins, h, w)
    modes = torch.cat([find_modes(p, max_modes=args.max_modes, check_values=False) for p in probs], 1)
    torch.save({"modes": modes, "disp": disp}, path)
    return modes.shape[1], modes.numel() * modes.element_size() / 2**20


def main() -> None:
    ap = target_parser(__doc__, repeat=5)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(*json.loads(args.child))))
        return
    import torch
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    torch.set_num_threads(args.threads)
    print(machine_line(args.threads))
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for i, size in enumerate(args.sizes):
            h, w = map(int, size.split("x"))
            path = os.path.join(tmp, f"modes_{size}.pt")
            n, input_mb = _modes(h, w, args, path)
            if i == 0:
                cold = _run(path, "numba", args, {"NUMBA_CACHE_DIR": os.path.join(tmp, "numba_cache")})
                print(f"D={args.bins}, threads={args.threads}, {args.members} members x <= {args.max_modes} modes "
                      f"(N={n} + label), best of {args.repeat}; numba compile (empty cache, first call at "
                      f"{size}): {cold['first']:.1f} s")
                print(f"{'size':>9} | {'torch':>9} | {'numba':>8} | {'torch/numba':>11} | {'x release':>9} | "
                      f"{'torch extra':>11} | {'numba extra':>11} | {'output':>7} | {'modes':>7} | {'K':>3} | "
                      f"{'same':>4} | {'numba 1st call':>14}")
            tr = _run(path, "torch", args)
            nb = _run(path, "numba", args)
            rows.append((size, tr, nb))
            release = RELEASE_S.get(size)
            x_release = f"{release / nb['time']:8.0f}x" if release else f"{'-':>9}"
            print(f"{size:>9} | {tr['time'] * 1e3:7.1f}ms | {nb['time'] * 1e3:6.1f}ms | {tr['time'] / nb['time']:10.1f}x | "
                  f"{x_release} | {tr['extra_mb']:9.1f}MB | {nb['extra_mb']:9.1f}MB | {nb['out_mb']:5.1f}MB | "
                  f"{input_mb:5.1f}MB | {nb['K']:3d} | {'yes' if tr['sha1'] == nb['sha1'] else 'NO':>4} | "
                  f"{nb['first'] * 1e3:12.1f}ms", flush=True)
            os.remove(path)


if __name__ == "__main__":
    main()
