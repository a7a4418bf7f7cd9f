"""Throughput of the toy world on this machine: scene generator and TinyStereoNet training.

Rows (each variant runs in its own fresh subprocess, so thread settings and peak memory are
isolated):

* generator: pairs/s of ``make_pair`` at H x W (default 64x128, D range (2, 44)), one process;
  and two one-process workers side by side (total pairs/s of both);
* net: training steps/s of ``TinyStereoNet`` (batch 8, H x W, D = 48, Adam, cross-entropy on
  the logits) for ``arch="gwc"`` and ``"concat"``: one process with 1 thread, one process with
  2 threads, and two one-thread processes side by side (total steps/s of both).

Ratios are against the 1-thread / 1-process row of the same block, measured in this run;
with ``--repeat N`` every row is the best of N runs (the CPUs may be shared).
Memory: ``peak RSS`` is the worker's ``ru_maxrss`` (peak resident set size of the whole
process: Python, torch, data); ``+RSS`` is that peak minus the RSS measured after imports and
setup (the model, optimiser and batch exist, nothing has run), i.e. what the timed work adds.

Usage::

    python benchmarks/toy_table.py            # ~1-2 minutes on an idle 2-core machine
    python benchmarks/toy_table.py --quick    # a few seconds per row
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # the working tree's package, even if another copy is installed


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _worker(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(args.threads)
    from _train_step import make_step

    from midas_loss.toy import SceneConfig, TinyStereoNet, make_pair

    cfg = SceneConfig(height=args.height, width=args.width, disp_range=(2.0, 44.0))
    if args.what == "generator":
        make_pair(10**6, cfg)  # warm-up: texture loading
        base = _rss_mb()
        t0 = time.perf_counter()
        for s in range(args.count):
            make_pair(args.offset + s, cfg)
        dt = time.perf_counter() - t0
    else:
        net = TinyStereoNet(48, arch=args.arch, seed=0)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(0)
        left = torch.rand(8, 3, args.height, args.width, generator=g)
        right = torch.rand(8, 3, args.height, args.width, generator=g)
        target = torch.randint(0, 44, (8, 1, args.height, args.width), generator=g)

        step = make_step(net, opt, left, right, target)

        base = _rss_mb()
        for _ in range(2):
            step()
        t0 = time.perf_counter()
        for _ in range(args.count):
            step()
        dt = time.perf_counter() - t0
    print(json.dumps({"count": args.count, "seconds": dt, "peak_mb": _peak_mb(), "base_mb": base}))


def _launch(
    what: str, threads: int, count: int, extra: list[str], offset: int = 0
) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        what,
        "--threads",
        str(threads),
        "--count",
        str(count),
        "--offset",
        str(offset),
        *extra,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)


def _collect(procs: list[subprocess.Popen]) -> list[dict]:
    out = []
    for p in procs:
        stdout, _ = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"worker failed with exit code {p.returncode}")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def _row(label: str, run, unit: str, ref: float | None, repeat: int) -> float:
    """Best of ``repeat`` runs of ``run()``, a list of worker results (side by side: the total
    work over the longest worker's time)."""
    rate = peak = extra = 0.0
    for _ in range(repeat):
        results = run()
        rate = max(rate, sum(r["count"] for r in results) / max(r["seconds"] for r in results))
        peak = max(peak, *(r["peak_mb"] for r in results))
        extra = max(extra, *(r["peak_mb"] - r["base_mb"] for r in results))
    ratio = "1.00x" if ref is None else f"{rate / ref:.2f}x"
    print(f"{label:<44} {rate:>9.2f} {unit:<8} {ratio:>7} {peak:>10.0f} {extra:>8.0f}", flush=True)
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--worker", choices=["generator", "net"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--count", type=int, default=0)
    ap.add_argument("--offset", type=int, default=0)
    ap.add_argument("--arch", default="gwc")
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=1, help="best of N runs per row")
    args = ap.parse_args()
    if args.worker:
        args.what = args.worker
        _worker(args)
        return

    pairs = 60 if args.quick else 300
    steps = 4 if args.quick else 20
    size = ["--height", str(args.height), "--width", str(args.width)]
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(
        f"toy world throughput, {args.height}x{args.width}, {os.cpu_count()} CPUs visible "
        f"(python {sys.version.split()[0]}), load average {os.getloadavg()[0]:.2f} at start"
    )
    print(f"{'variant':<44} {'rate':>9} {'':<8} {'ratio':>7} {'peak RSS':>10} {'+RSS':>8}")
    print(f"{'':<44} {'':>9} {'':<8} {'':>7} {'MiB':>10} {'MiB':>8}")
    rep = max(args.repeat, 1)
    gen = ("generator", pairs, size)
    ref = _row(
        "generator make_pair, 1 process",
        lambda: _collect([_launch(gen[0], 1, gen[1], gen[2])]),
        "pairs/s",
        None,
        rep,
    )
    _row(
        "generator make_pair, 2 processes side by side",
        lambda: _collect([_launch(gen[0], 1, gen[1], gen[2], offset=o) for o in (0, pairs)]),
        "pairs/s",
        ref,
        rep,
    )
    for arch in ("gwc", "concat"):
        extra = [*size, "--arch", arch]
        ref = _row(
            f"net {arch} train step B=8 D=48, 1 thread",
            lambda extra=extra: _collect([_launch("net", 1, steps, extra)]),
            "steps/s",
            None,
            rep,
        )
        _row(
            f"net {arch} train step B=8 D=48, 2 threads",
            lambda extra=extra: _collect([_launch("net", 2, steps, extra)]),
            "steps/s",
            ref,
            rep,
        )
        _row(
            f"net {arch} train step, 2 x 1-thread processes",
            lambda extra=extra: _collect([_launch("net", 1, steps, extra) for _ in range(2)]),
            "steps/s",
            ref,
            rep,
        )
    print(f"load average {os.getloadavg()[0]:.2f} at the end (other processes share these CPUs)")


if __name__ == "__main__":
    main()
