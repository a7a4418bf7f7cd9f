"""How many modes per member does MidasTarget need? Prints L1(target(cap), target(all)).

    python benchmarks/max_modes_study.py [--size 48 64] [--members 9]

For each cap K, builds the paper-preset target from the same ensemble with ``max_modes=K``
and with ``max_modes=None`` (exact), renders both (``render_mixture``) and reports the
per-pixel L1 distance between the two distributions: mean, 99th percentile and max over valid
pixels. The default ``DEFAULT_MAX_MODES`` is the smallest cap whose mean L1 is below 1e-3 on
both volume families.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _volumes import ensemble

from midas_loss import count_modes, midas_target
from midas_loss.mixture import render_mixture

FAMILIES = {"rough (median ~10 modes)": {"floor": 0.05, "roughness": 1.0},
            "very rough (median ~74 modes)": {"floor": 0.2, "roughness": 0.5}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, nargs=2, default=(48, 64))
    ap.add_argument("--bins", type=int, default=192)
    ap.add_argument("--members", type=int, default=9)
    ap.add_argument("--caps", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 8, 10, 12, 16])
    args = ap.parse_args()
    h, w = args.size
    for name, kw in FAMILIES.items():
        members, disp = ensemble(args.members, 1, args.bins, h, w, **kw)
        counts = torch.stack([count_modes(m) for m in members]).float()
        print(f"\n{name}: modes per member-pixel median {counts.median():.0f}, "
              f"> 5 in {100 * (counts > 5).float().mean():.0f} %, max {counts.max():.0f}")
        exact = render_mixture(midas_target(members, disp, max_modes=None), args.bins)
        print(f"{'max_modes':>9} | {'mean L1':>9} | {'p99 L1':>9} | {'max L1':>9}")
        for cap in args.caps:
            approx = render_mixture(midas_target(members, disp, max_modes=cap), args.bins)
            l1 = (approx - exact).abs().sum(1).flatten()
            print(f"{cap:>9} | {l1.mean():9.2e} | {l1.quantile(0.99):9.2e} | {l1.max():9.2e}")


if __name__ == "__main__":
    main()
