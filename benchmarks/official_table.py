"""Official preset (midas_loss.official) against the authors' release: time and peak memory.

Inputs are ``benchmarks/_volumes.py`` noisy volumes (1, 192, H, W) (and a 9-member ensemble for
the clustering). ``paper_*`` rows are the paper preset (``find_modes`` uncapped and with
``max_modes=8``, ``cluster_modes`` of their modes), ``ours_*`` the official preset; both are
compared with the release's ``mode_split`` / ``mode_clustering``; ``*_target`` rows are the whole
official target of the 9 members (``ours_target``: the vectorized code, ``fused_target``: the
compiled fused kernel, ``official_target(backend="numba")``, when numba is installed;
``release_target``: the release's ``mode_split`` of every member, then ``mode_clustering`` with
the label point appended three times). Each measurement runs in a fresh child process; columns:

* ``ms``: best wall-clock time of ``--repeat`` calls (``cpu ms``: process CPU time of that
  call, less sensitive to other load on a shared machine);
* ``peak MB``: the child's peak resident memory during the calls (``VmHWM``, reset through
  ``/proc/self/clear_refs`` just before the first call) minus its resident memory at that
  moment, i.e. the extra memory the call needed at its high point (inputs already resident;
  Linux only), from a second child run with ``MALLOC_MMAP_THRESHOLD_=131072`` so that freed
  large buffers leave the process instead of staying resident in the allocator's heap (the
  timing child runs with the default allocator settings);
* ``x release``: release time / ours, when ``--release`` (or ``MIDAS_RELEASE``) points at a
  checkout of xxxupeng/MIDAS (only ``generation.py`` is read: its functions are compiled from
  the file, its script body is not run).

    python benchmarks/official_table.py --release /path/to/MIDAS [--sizes 128x256 256x512]
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from midas_loss.kernels.runtime import HAVE_NUMBA

sys.path.insert(0, os.path.dirname(__file__))


def release_functions(root: str | None) -> dict | None:
    """``mode_split`` / ``mode_clustering`` compiled from the release's generation.py."""
    if not root or not (Path(root) / "generation.py").is_file():
        return None
    tree = ast.parse((Path(root) / "generation.py").read_text())
    wanted = {"mode_fit", "mode_split", "mode_clustering"}
    body = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in wanted]
    space: dict = {"torch": torch, "F": torch.nn.functional}
    exec(compile(ast.Module(body=body, type_ignores=[]), "generation.py", "exec"), space)
    return space


def child(kind: str, h: int, w: int, repeat: int, release: str | None) -> dict:
    from _memory import peak_extra_mib
    from _volumes import ensemble, noisy_volume

    from midas_loss import cluster_modes, find_modes
    from midas_loss.official import (
        official_cluster_modes,
        official_find_modes,
        official_target,
    )

    rel = release_functions(release)
    if kind in ("sum", "ours_split", "release_split", "paper_split", "paper_split8"):
        vol = noisy_volume(1, 192, h, w)
        fn = {
            "sum": lambda: vol.sum(1),
            "paper_split": lambda: find_modes(vol, check_values=False),
            "paper_split8": lambda: find_modes(vol, max_modes=8, check_values=False),
            "ours_split": lambda: official_find_modes(vol, check_values=False),
            "release_split": lambda: rel["mode_split"](vol.clone()),
        }[kind]
    else:
        members, disp = ensemble(9, 1, 192, h, w)
        if kind in ("ours_target", "fused_target"):
            backend = "torch" if kind == "ours_target" else "numba"
            fn = lambda: official_target(members, disp, backend=backend, check_values=False)  # noqa: E731
        elif kind == "release_target":
            def fn() -> None:
                pts = torch.cat([rel["mode_split"](m.clone()) for m in members])
                gt = torch.stack((torch.ones_like(disp), disp, torch.ones_like(disp) * 0.8), 1)
                rel["mode_clustering"](torch.cat((pts, gt.repeat(3, 1, 1, 1))), radius=3, minpts=2)
        elif kind in ("paper_cluster", "paper_cluster8"):
            cap = 8 if kind == "paper_cluster8" else None
            modes = torch.cat([find_modes(m, max_modes=cap, check_values=False) for m in members], 1)
            fn = lambda: cluster_modes(modes, disp, 192)  # noqa: E731
        elif kind == "ours_cluster":
            modes = torch.cat([official_find_modes(m, check_values=False) for m in members], 1)
            fn = lambda: official_cluster_modes(modes, disp, check_values=False)  # noqa: E731
        else:
            pts = torch.cat([rel["mode_split"](m.clone()) for m in members])
            gt = torch.stack((torch.ones_like(disp), disp, torch.ones_like(disp) * 0.8), 1)
            pts = torch.cat((pts, gt.repeat(3, 1, 1, 1)))
            fn = lambda: rel["mode_clustering"](pts.clone(), radius=3, minpts=2)  # noqa: E731

    def timed() -> tuple[float, float]:
        best, cpu = float("inf"), float("inf")
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            best, cpu = min(best, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
        return best, cpu

    fn()  # warm-up: loads (or compiles) the numba kernels, which is not the call's memory
    (best, cpu), peak = peak_extra_mib(timed)
    return {"ms": best * 1e3, "cpu": cpu * 1e3, "peak": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["128x256", "256x512"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--release", default=os.environ.get("MIDAS_RELEASE"))
    ap.add_argument("--child", nargs=3, metavar=("KIND", "H", "W"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        kind, h, w = args.child[0], int(args.child[1]), int(args.child[2])
        print(json.dumps(child(kind, h, w, args.repeat, args.release)))
        return
    kinds = ["sum", "paper_split", "paper_split8", "ours_split", "paper_cluster", "paper_cluster8", "ours_cluster"]
    kinds += ["ours_target"] + (["fused_target"] if HAVE_NUMBA else [])
    if release_functions(args.release) is not None:
        kinds += ["release_split", "release_cluster", "release_target"]
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(
        f"threads={args.threads}, repeat={args.repeat}, D=192, noisy volumes, 9 members for clustering"
    )
    print(f"{'size':>9} {'what':>16} {'ms':>9} {'cpu ms':>9} {'peak MB':>8} {'x release':>9}")
    for size in args.sizes:
        h, w = (int(v) for v in size.split("x"))
        res = {}
        for kind in kinds:
            rep = 1 if kind.startswith("release") else args.repeat
            cmd = [
                sys.executable,
                __file__,
                "--child",
                kind,
                str(h),
                str(w),
                "--repeat",
                str(rep),
                "--threads",
                str(args.threads),
            ]
            if args.release:
                cmd += ["--release", args.release]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            res[kind] = json.loads(out.strip().splitlines()[-1])
            env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="131072")
            cmd[cmd.index("--repeat") + 1] = "1"
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
            res[kind]["peak"] = json.loads(out.strip().splitlines()[-1])["peak"]
        for kind in kinds:
            r = res[kind]
            ratio = ""
            base = "release_" + kind.split("_")[-1].rstrip("8")
            if kind != "sum" and not kind.startswith("release") and base in res:
                ratio = f"{res[base]['ms'] / r['ms']:.1f}"
            print(
                f"{size:>9} {kind:>16} {r['ms']:9.1f} {r['cpu']:9.1f} {r['peak']:8.1f} {ratio:>9}"
            )


if __name__ == "__main__":
    main()
