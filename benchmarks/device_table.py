"""One-shot device check: agreement with the CPU and timings of the hot paths on one device.

    python benchmarks/device_table.py --device cuda [--sizes 256x512 540x960]

Meant as the single prepared script of a session that has a GPU for a few minutes (it also runs
on ``--device cpu``). For each size it checks that ``find_modes``, ``cluster_modes``, the loss
and ``dme`` on the device agree with the CPU on the same input, then prints the best-of-N time
of each against one read pass (``prob.sum(1)``) on that device, and the peak device memory
(CUDA only).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _volumes import ensemble, noisy_volume

from midas_loss import MixtureLaplacianCE, cluster_modes, dme, find_modes


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_ms(fn, device: torch.device, repeat: int) -> float:
    fn()
    _sync(device)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--sizes", nargs="+", default=["256x512", "540x960"])
    ap.add_argument("--members", type=int, default=9)
    ap.add_argument("--max-modes", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    dev = torch.device(args.device)
    print(f"device {dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'}), "
          f"D=192, {args.members} members, max_modes={args.max_modes}, best of {args.repeat}")
    print(f"{'size':>9} | {'read':>8} | {'find_modes':>10} | {'x read':>6} | {'cluster':>9} | "
          f"{'loss f+b':>9} | {'dme':>8} | {'peak MB':>8} | agreement with CPU")
    for size in args.sizes:
        run_size(size, dev, args)


def run_size(size: str, dev: torch.device, args: argparse.Namespace) -> None:
    """Agreement and timings at one image size; prints one table row."""
    h, w = map(int, size.split("x"))
    members, disp = ensemble(args.members, 1, 192, h, w)
    prob = noisy_volume(1, 192, h, w)
    cpu_modes = find_modes(prob, max_modes=args.max_modes)
    g_prob, g_disp = prob.to(dev), disp.to(dev)
    g_members = [m.to(dev) for m in members]
    g_modes = find_modes(g_prob, max_modes=args.max_modes)
    err_modes = (g_modes.cpu() - cpu_modes).abs().max().item()
    modes_all = torch.cat([find_modes(m, max_modes=args.max_modes) for m in g_members], 1)
    params = cluster_modes(modes_all, g_disp, 192)
    cpu_params = cluster_modes(modes_all.cpu(), disp, 192)
    err_params = (params.cpu() - cpu_params).abs().max().item() if params.shape == cpu_params.shape else float("inf")
    loss_fn = MixtureLaplacianCE(192, from_logits=True)
    logits = torch.randn(4, 192, h, w, device=dev, requires_grad=True)
    params4 = params.expand(4, -1, -1, -1, -1).contiguous()
    disp4 = g_disp.expand(4, -1, -1).contiguous()
    err_dme = (dme(g_prob).cpu() - dme(prob)).abs().max().item()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)

    def loss_step() -> None:
        loss_fn(logits, params4, disp4).backward()

    t_read = best_ms(lambda: g_prob.sum(1), dev, args.repeat)
    t_modes = best_ms(lambda: find_modes(g_prob, max_modes=args.max_modes, check_values=False), dev, args.repeat)
    t_cluster = best_ms(lambda: cluster_modes(modes_all, g_disp, 192), dev, args.repeat)
    t_loss = best_ms(loss_step, dev, args.repeat)
    t_dme = best_ms(lambda: dme(g_prob, check_values=False), dev, args.repeat)
    peak = torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else float("nan")
    print(f"{size:>9} | {t_read:6.2f}ms | {t_modes:8.1f}ms | {t_modes / t_read:6.1f} | {t_cluster:7.1f}ms | "
          f"{t_loss:7.1f}ms | {t_dme:6.1f}ms | {peak:8.0f} | "
          f"modes {err_modes:.1e}, clusters {err_params:.1e}, dme {err_dme:.1e}")


if __name__ == "__main__":
    main()
