"""The cost of the paper's baselines next to MIDAS's, per image: building the target from the
members' volumes (or, for ADL, from the label) and one loss step on it.

For each image size h x w (B = 1, D bins, M synthetic members from ``_volumes.ensemble``):

* ``target ms``: median time of building the target (``MidasTarget()`` on the default back-end,
  compiled numba on the CPU; ``MidasTarget(backend="torch")``, the device's code on the CPU;
  ``adl_target`` likewise, ``adl (numba)`` the default back-end and ``adl`` the torch code
  (``backend="torch"``); ``distillation_target`` per method);
* ``+RSS MiB``: how far the resident size rose above its level before that call;
* ``target MiB``: the size of what is built (mode parameters (K, 3, h, w) or dense (D, h, w), float32),
  i.e. what a cache file (uncompressed) or the online step holds;
* ``loss ms``: forward and backward of the loss the family picks (``loss_for_target``) on one
  (1, D, h, w) prediction;
* ``ops``: ATen operations (GPU kernel launches) of building the target under
  ``MIDAS_SCHEDULE=device`` (the device's code, so both rows of MIDAS and of ADL count the torch path; counted
  on a 4 x 16 image with the value checks: they do not grow with the image).

Usage::

    python benchmarks/baselines_table.py                      # 128x256 and 256x512, D 192, 4 members
    python benchmarks/baselines_table.py --sizes 540x960      # SceneFlow size (about 6 GB)
    python benchmarks/baselines_table.py --quick              # seconds (the smoke test's size)
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # the working tree's package, even if another copy is installed
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # _machine, _memory, _volumes

import torch  # noqa: E402
from _machine import machine_line  # noqa: E402
from _memory import peak_extra_mib  # noqa: E402
from _volumes import ensemble  # noqa: E402

from midas_loss import (  # noqa: E402
    DISTILLATION_METHODS,
    MidasTarget,
    adl_target,
    build_target,
    distillation_target,
    loss_for_target,
)
from midas_loss.kernels.launches import OpCounter  # noqa: E402

Builder = Callable[[list[torch.Tensor], torch.Tensor, int], torch.Tensor]


def _builders() -> dict[str, tuple[str, Builder]]:
    """Row name -> (family name, how the target is built)."""
    rows: dict[str, tuple[str, Builder]] = {
        "midas (numba)": ("midas", lambda v, y, d: MidasTarget()(v, y)),
        "midas (torch)": ("midas", lambda v, y, d: MidasTarget(backend="torch")(v, y)),
        "adl (numba)": ("adl", lambda v, y, d: adl_target(y, d)),
        "adl": ("adl", lambda v, y, d: adl_target(y, d, backend="torch")),
    }
    for m in DISTILLATION_METHODS:
        rows[m] = (m, lambda v, y, d, m=m: distillation_target(v, y, method=m))
    return rows


def _median_ms(fn: Callable[[], object], repeat: int) -> float:
    fn()  # warm-up: compiled kernels, allocator
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _ops(fn: Callable[[], object]) -> int:
    old = os.environ.get("MIDAS_SCHEDULE")
    os.environ["MIDAS_SCHEDULE"] = "device"
    try:
        with OpCounter() as ops:
            fn()
    finally:
        if old is None:
            del os.environ["MIDAS_SCHEDULE"]
        else:
            os.environ["MIDAS_SCHEDULE"] = old
    return ops.total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["128x256", "256x512"])
    ap.add_argument("--bins", type=int, default=192)
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="one tiny size, D 24, 2 members, 1 repeat")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.bins, args.members, args.repeat = ["8x32"], 24, 2, 1
    torch.set_num_threads(args.threads)
    print(machine_line())
    print(f"D = {args.bins}, M = {args.members} members, B = 1, median of {args.repeat}")
    rows = _builders()
    ops: dict[str, int] = {}
    header = f"{'size':>9} {'target':<15} {'target ms':>10} {'+RSS MiB':>9} {'target MiB':>11} {'loss ms':>9} {'ops':>6}"
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        h, w = (int(s) for s in size.split("x"))
        vols, label = ensemble(args.members, 1, args.bins, h, w)
        for name, (family, build) in rows.items():
            def run(build: Builder = build, vols: list[torch.Tensor] = vols, label: torch.Tensor = label) -> torch.Tensor:
                return build(vols, label, args.bins)

            out, extra = peak_extra_mib(run)
            if name not in ops:
                small = ensemble(args.members, 1, args.bins, 4, 16)
                ops[name] = _ops(lambda build=build, small=small: build(small[0], small[1], args.bins))
            ms = _median_ms(run, args.repeat)
            loss = loss_for_target(build_target(family), args.bins)  # type: ignore[arg-type]
            logits = torch.randn(1, args.bins, h, w, requires_grad=True)

            def step(
                loss: torch.nn.Module = loss, out: torch.Tensor = out, logits: torch.Tensor = logits,
                label: torch.Tensor = label,
            ) -> None:
                loss(torch.softmax(logits, 1), out, label).backward()

            loss_ms = _median_ms(step, args.repeat)
            mib = out.numel() * 4 / 2**20
            print(f"{size:>9} {name:<15} {ms:>10.1f} {extra:>9.0f} {mib:>11.1f} {loss_ms:>9.1f} {ops[name]:>6}")
            del out


if __name__ == "__main__":
    main()
