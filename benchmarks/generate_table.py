"""End-to-end ``midas-loss generate`` throughput on the CPU: in order against overlapped.

Writes a toy data set (``write_toy_dataset``, procedural textures), then runs the command
twice on it with an ensemble of untrained ``TinyStereoNet`` members (this file's
:func:`members`): ``--target-device device`` (members, then target and writing, image after
image) and ``--target-device cpu`` (targets built and written by a CPU worker process while
the members run on the next image). Prints images/s, each stage's time from the summary, and
the overlapped run's wall time against the slower stage of the ordered run alone (the
overlap's ideal is 1.0), and the CPU seconds each run used (the command and its workers):
equal CPU seconds with a longer wall time mean the cores were already busy. Both runs' files
are compared byte for byte.

    python benchmarks/generate_table.py [--images 32] [--height 128] [--width 256] [--bins 48]
        [--threads N]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
BINS = int(os.environ.get("GENERATE_TABLE_BINS", "48"))


def members() -> list[torch.nn.Module]:
    """The ensemble: three untrained TinyStereoNet (D from ``GENERATE_TABLE_BINS``)."""
    from midas_loss.toy import TinyStereoNet

    return [TinyStereoNet(BINS, width=16, blocks=2, seed=s) for s in range(3)]


def _run(args: list[str], env: dict[str, str]) -> tuple[float, dict[str, float], str]:
    t = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run(
        [sys.executable, "-m", "midas_loss", *args], env=env, capture_output=True, text=True
    )
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"midas-loss generate failed:\n{r.stderr}")
    m = re.search(
        r"stages: inference ([\d.]+) s, target ([\d.]+) s, writing ([\d.]+) s, "
        r"overlapped ([\d.]+) s \(targets on (\w+)",
        r.stderr,
    )
    t_run = re.search(r"time: ([\d.]+) s", r.stderr)
    if m is None or t_run is None:
        raise SystemExit(f"no stage times in the summary:\n{r.stderr}")
    keys = ("inference", "target", "writing", "overlap")
    stages = {k: float(v) for k, v in zip(keys, m.groups()[:4], strict=True)}
    stages["run"] = float(t_run.group(1))
    stages["process"] = wall
    # CPU seconds of the command and everything it waited for (its workers included)
    stages["cpu"] = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return wall, stages, m.group(5)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=32)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--bins", type=int, default=BINS)
    p.add_argument("--preset", choices=("paper", "official"), default="paper")
    p.add_argument(
        "--threads", type=int, default=None, help="torch threads of both runs (OMP_NUM_THREADS)"
    )
    a = p.parse_args()
    threads = a.threads or torch.get_num_threads()

    from midas_loss.toy import PROCEDURAL_TEXTURES, SceneConfig, write_toy_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        cfg = SceneConfig(
            height=a.height,
            width=a.width,
            disp_range=(2.0, a.bins - 4.0),
            textures=PROCEDURAL_TEXTURES,
        )
        lst = write_toy_dataset(root, a.images, cfg, occlusion=False)
        env = dict(
            os.environ,
            GENERATE_TABLE_BINS=str(a.bins),
            PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        )
        if a.threads:
            env["OMP_NUM_THREADS"] = str(a.threads)
        base = [
            "generate",
            "--list", str(lst),
            "--root", str(root),
            "--ensemble", f"{Path(__file__).resolve()}:members",
            "--normalize", "unit",
            "--preset", a.preset,
            "--workers", "1",
            "--no-progress",
        ]  # fmt: skip
        rows = {}
        for mode in ("device", "cpu"):
            out = Path(tmp) / mode
            rows[mode] = _run([*base, "--out", str(out), "--target-device", mode], env)
        files = {m: sorted((Path(tmp) / m).rglob("*.npz")) for m in rows}
        same = len(files["device"]) == a.images and all(
            x.read_bytes() == y.read_bytes()
            for x, y in zip(files["device"], files["cpu"], strict=True)
        )

    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(f"{threads} member"))
    print(
        f"torch {torch.__version__}; "
        f"{a.images} toy images {a.height}x{a.width}, D={a.bins}, 3 TinyStereoNet members, "
        f"preset {a.preset}, one run each"
    )
    head = (
        f"{'targets':<22} {'images/s':>9} {'run s':>7} {'infer s':>8} {'target s':>9} "
        f"{'write s':>8} {'overlap s':>10} {'CPU s':>7}"
    )
    print(head)
    print("-" * len(head))
    for mode, label in (("device", "in order (device)"), ("cpu", "overlapped (cpu x1)")):
        _, s, _ = rows[mode]
        print(
            f"{label:<22} {a.images / s['run']:>9.2f} {s['run']:>7.1f} {s['inference']:>8.1f} "
            f"{s['target']:>9.1f} {s['writing']:>8.1f} {s['overlap']:>10.1f} {s['cpu']:>7.1f}"
        )
    seq, ovl = rows["device"][1], rows["cpu"][1]
    slower = max(seq["inference"], seq["target"] + seq["writing"])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average (1 min) after the runs: {load:.1f} on {os.cpu_count()} cores")
    print(
        f"overlapped / slower stage alone (in order): {ovl['run'] / slower:.2f}x "
        f"(target <= 1.2x); in order / overlapped: {seq['run'] / ovl['run']:.2f}x; "
        f"files identical: {same}"
    )


if __name__ == "__main__":
    main()
