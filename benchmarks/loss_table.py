"""Time and peak memory of the MIDAS loss (forward + backward) against the dense baseline.

    python benchmarks/loss_table.py [--sizes 64x128 128x256 256x512] [--threads 2] [--device cpu]

B = 4, K = 5, D = 192 by default. ``ours`` is :func:`midas_loss.losses.mixture_laplacian_ce`;
``dense`` is :func:`bench_loss.dense_mixture_ce`, the released code's approach that builds the
(B, K, D, H, W) tensor. Each measurement runs in a fresh subprocess (after a tiny warm-up call
that loads the code pages and thread pool); on CPU the peak extra
memory is the growth of the peak RSS (ru_maxrss) over the RSS with the inputs allocated, on
CUDA ``max_memory_allocated`` over the allocated memory before the call. Both include the
(B, D, H, W) gradient of the prediction. Times are the best of ``--repeat`` calls (the dense
baseline at sizes listed in ``--dense-once`` runs once: it takes tens of seconds and ~5 GB).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _rss_kb() -> int:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") // 1024


def _child(impl: str, h: int, w: int, b: int, k: int, d: int, device: str, repeat: int) -> dict:
    import resource

    import torch

    sys.path.insert(0, HERE)
    from bench_loss import dense_mixture_ce, make_inputs, ours, step

    fn = {"ours": ours, "dense": dense_mixture_ce}[impl]
    step(
        fn, *make_inputs(b, k, d, 8, 16, device=device)
    )  # load the code pages and thread pool first
    pred, params, disp = make_inputs(b, k, d, h, w, device=device)
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
    else:
        base = _rss_kb() * 1024
    times, cpu_times = [], []
    loss = None
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        loss = step(fn, pred, params, disp)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    if cuda:
        peak = torch.cuda.max_memory_allocated() - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    return {
        "time": min(times),
        "cpu": min(cpu_times),
        "peak_mb": peak / 2**20,
        "loss": float(loss),
        "grad_mb": pred.numel() * 4 / 2**20,
    }


def run(impl: str, h: int, w: int, args, repeat: int) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        json.dumps([impl, h, w, args.batch, args.modes, args.bins, args.device, repeat]),
    ]
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--sizes", nargs="+", default=["64x128", "128x256", "256x512"])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--modes", type=int, default=5)
    ap.add_argument("--bins", type=int, default=192)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--dense-once",
        nargs="*",
        default=["256x512"],
        help="sizes where the dense baseline runs once",
    )
    ap.add_argument(
        "--skip-dense", nargs="*", default=[], help="sizes where the dense baseline is not run"
    )
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(*json.loads(args.child))))
        return
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(
        f"B={args.batch}, K={args.modes}, D={args.bins}, device={args.device}, "
        f"threads={args.threads}, forward+backward, best of {args.repeat} "
        f"(dense once at {' '.join(args.dense_once) or '-'}); load average {load:.1f}"
    )
    cols = [
        ("size", 8), ("ours wall", 10), ("dense wall", 10), ("speed-up", 8), ("ours cpu", 9),
        ("dense cpu", 9), ("cpu ratio", 9), ("ours peak", 10), ("dense peak", 10),
        ("mem ratio", 9), ("grad", 7), ("|loss diff|", 11),
    ]  # fmt: skip
    print(" | ".join(f"{name:>{width}}" for name, width in cols))
    for size in args.sizes:
        h, w = map(int, size.split("x"))
        o = run("ours", h, w, args, args.repeat)
        if size in args.skip_dense:
            dn = None
        else:
            dn = run("dense", h, w, args, 1 if size in args.dense_once else args.repeat)

        row = [size, f"{o['time']:.3f}s", "-", "-", f"{o['cpu']:.2f}s", "-", "-"]
        row += [f"{o['peak_mb']:.0f}MB", "-", "-", f"{o['grad_mb']:.0f}MB", "-"]
        if dn is not None:
            row[2] = f"{dn['time']:.3f}s"
            row[3] = f"{dn['time'] / o['time']:.1f}x"
            row[5] = f"{dn['cpu']:.2f}s"
            row[6] = f"{dn['cpu'] / o['cpu']:.1f}x"
            row[8] = f"{dn['peak_mb']:.0f}MB"
            row[9] = f"{o['peak_mb'] / dn['peak_mb']:.3f}"
            row[11] = f"{abs(o['loss'] - dn['loss']):.2e}"
        print(" | ".join(f"{v:>{width}}" for v, (_, width) in zip(row, cols, strict=True)))


if __name__ == "__main__":
    main()
