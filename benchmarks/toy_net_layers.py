"""The layer choices of ``TinyStereoNet`` side by side: training steps per second.

Variants, alternated round by round in one process (so drifts of a shared machine hit each
alike), each a training step (forward, cross-entropy on the logits, backward, Adam) at
batch 8, H x W (default 64x128), D = 48, with ``--threads`` torch threads (default 1, as the
mini-pipeline's workers):

* ``F.interpolate``: both trilinear resizes by ``F.interpolate``, contiguous 3-D volumes
  (the network before the change);
* ``separable``: the resizes as three small matrix products (``net._resize_trilinear``);
* ``separable + channels-last``: also channels-last 3-D volumes (the network as shipped).

Every variant computes the same function (tests/test_toy_net.py checks the resize against
``F.interpolate``). Printed: best and median seconds per step over ``--rounds`` rounds of
``--steps`` steps, and the ratio of each variant's median to the first's.

Usage::

    python benchmarks/toy_net_layers.py            # about a minute on an idle 2-core machine
    python benchmarks/toy_net_layers.py --arch concat --rounds 3
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # the working tree's package, even if another copy is installed

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from _train_step import make_step  # noqa: E402

from midas_loss.toy import net as net_module  # noqa: E402


def _interpolate(
    x: torch.Tensor, size: tuple[int, int, int], keep: tuple[int, int, int] | None = None
) -> torch.Tensor:
    y = F.interpolate(x, size=size, mode="trilinear", align_corners=False)
    k = keep or size
    return y[..., : k[0], : k[1], : k[2]]


VARIANTS = {
    "F.interpolate": (_interpolate, torch.contiguous_format),
    "separable": (net_module._resize_trilinear, torch.contiguous_format),
    "separable + channels-last": (net_module._resize_trilinear, torch.channels_last_3d),
}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--arch", choices=("gwc", "concat"), default="gwc")
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per variant and round")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    b, h, w = 8, args.height, args.width
    left, right = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)
    target = torch.randint(0, 44, (b, 1, h, w), generator=g)
    steps = {}
    for name in VARIANTS:
        net = net_module.TinyStereoNet(48, arch=args.arch, seed=0)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        steps[name] = make_step(net, opt, left, right, target)
    times: dict[str, list[float]] = {name: [] for name in VARIANTS}
    saved = net_module._resize_trilinear, net_module._VOLUME_FORMAT
    try:
        for r in range(args.rounds + 1):  # round 0 warms up
            for name, (resize, fmt) in VARIANTS.items():
                net_module._resize_trilinear, net_module._VOLUME_FORMAT = resize, fmt
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    steps[name]()
                if r:
                    times[name].append((time.perf_counter() - t0) / args.steps)
    finally:
        net_module._resize_trilinear, net_module._VOLUME_FORMAT = saved
    print(
        f"TinyStereoNet({args.arch}) training step, batch {b}, {h}x{w}, D = 48; "
        f"{platform.machine()}, {os.cpu_count()} CPUs, {args.threads} torch thread(s), "
        f"torch {torch.__version__}; {args.rounds} rounds x {args.steps} steps"
    )
    print(f"{'variant':<28} {'best s':>8} {'median s':>9} {'speed-up':>9}")
    ref = statistics.median(times["F.interpolate"])
    for name, t in times.items():
        med = statistics.median(t)
        print(f"{name:<28} {min(t):>8.3f} {med:>9.3f} {ref / med:>8.2f}x")


if __name__ == "__main__":
    main()
