"""max_modes on trained networks: L1(target(max_modes=K), target(max_modes=None)) for a toy ensemble.

    python examples/mini_pipeline.py --out midas_demo      # trains the ensemble (or --quick)
    python benchmarks/max_modes_toy.py --checkpoints midas_demo/checkpoints

The sibling of ``benchmarks/max_modes_study.py`` (which uses synthetic volumes) with the
volumes of *trained* networks: the mini-pipeline's ensemble members (``member_*.pt``, toy
``TinyStereoNet`` trained with LaplacianCE). Two inputs: held-out procedural scenes (the
training distribution; seeds far from the training set's) and the real Motorcycle pair at half
resolution (D = 48, a domain shift, which is where the members disagree most).

For each cap K the paper-preset target is built with ``max_modes=K`` and with
``max_modes=None`` (every mode), both are rendered (``render_mixture``) and the per-pixel L1
distance between the two distributions is reported over the pixels with ground truth: mean,
99th percentile and max, plus the time of ``midas_target`` on this machine (one thread).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from midas_loss import count_modes, midas_target  # noqa: E402
from midas_loss.mixture import render_mixture  # noqa: E402
from midas_loss.toy import SceneConfig, load_motorcycle, make_pair  # noqa: E402
from midas_loss.toy.training import load_members  # noqa: E402


def volumes(
    members: list[torch.nn.Module], name: str, scenes: int
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Member volumes (1 or N, D, H, W) and the label for one input family."""
    d = members[0].max_disp
    if name == "motorcycle":
        pair = load_motorcycle("half")
        left, right, disp = pair.left[None], pair.right[None], pair.disparity[None]
    else:
        cfg = SceneConfig(height=64, width=128, disp_range=(2.0, min(44.0, d - 4.0)))
        pairs = [make_pair(10**6 + i, cfg) for i in range(scenes)]
        left = torch.stack([p.left for p in pairs])
        right = torch.stack([p.right for p in pairs])
        disp = torch.stack([p.disparity for p in pairs])
    with torch.no_grad():
        return [m(left, right) for m in members], disp


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--checkpoints", default="midas_demo/checkpoints", help="folder with member_*.pt"
    )
    ap.add_argument("--caps", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 8, 10, 12, 16])
    ap.add_argument("--scenes", type=int, default=8, help="held-out toy scenes")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    paths = sorted(glob.glob(os.path.join(args.checkpoints, "member_*.pt")))
    if not paths:
        sys.exit(f"no member_*.pt in {args.checkpoints}: run examples/mini_pipeline.py first")
    members = load_members(paths)
    d = members[0].max_disp
    print(
        f"{len(members)} members from {args.checkpoints}: "
        + ", ".join(os.path.basename(p)[7:-3] for p in paths)
        + f"; D = {d}"
    )
    for name in ("toy scenes", "motorcycle"):
        vols, disp = volumes(members, name, args.scenes)
        valid = torch.isfinite(disp) & (disp > 0) & (disp < d)
        counts = torch.stack([count_modes(v) for v in vols]).float()  # (M, B, H, W)
        c = counts[:, valid]
        print(
            f"\n{name} ({tuple(disp.shape)}): modes per member-pixel median {c.median():.0f}, "
            f"mean {c.mean():.1f}, > 5 in {100 * (c > 5).float().mean():.1f} %, "
            f"> 8 in {100 * (c > 8).float().mean():.1f} %, max {c.max():.0f}"
        )
        t0 = time.perf_counter()
        exact_params = midas_target(vols, disp, max_modes=None)
        t_exact = time.perf_counter() - t0
        exact = render_mixture(exact_params, d)
        print(
            f"{'max_modes':>9} | {'mean L1':>9} | {'p99 L1':>9} | {'max L1':>9} | {'K out':>5} | {'time s':>7}"
        )
        for cap in args.caps:
            t0 = time.perf_counter()
            params = midas_target(vols, disp, max_modes=cap)
            t = time.perf_counter() - t0
            l1 = (render_mixture(params, d) - exact).abs().sum(1)[valid].double()
            print(
                f"{cap:>9} | {l1.mean():9.2e} | {l1.quantile(0.99):9.2e} | {l1.max():9.2e} | "
                f"{params.shape[1]:>5} | {t:7.2f}"
            )
        print(
            f"{'None':>9} | {0:9.2e} | {0:9.2e} | {0:9.2e} | {exact_params.shape[1]:>5} | {t_exact:7.2f}"
        )


if __name__ == "__main__":
    main()
