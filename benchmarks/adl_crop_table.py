"""ADL's target cached on the full image and cropped, against ADL's target built on the crop.

The ADL release builds its target in the training step, on the training crop: its 1 x window
label window reads the crop's labels with reflect padding at the crop's left and right edges.
``midas-loss generate --target adl`` builds it once on the full image, and training crops the
cached parameters with the images. Inside a crop both read the same labels; only in the
``window // 2`` columns next to the crop's left and right edges does the full image's window
read the true neighbours where the crop's reads their reflection. This script measures how
much that changes, on a real label: Middlebury 2014 Motorcycle as scikit-image ships it
(500x741, disparities ~7-60, ``+inf`` where there is no ground truth), D = 192.

For each crop size h x w, ``--crops`` random crops (offsets uniform over the image, seeded):
the full label's ``ADLTarget(num_bins=D)`` cropped, and ``ADLTarget(num_bins=D)`` of the crop's
label, both rendered with ``render_mixture(..., normalize=False)`` (the release's target, whose
weights may sum to less than 1), compared bin by bin. Columns:

* ``differ``: the fraction of the crops' pixels whose rendered target differs by more than
  ``--tol`` (1e-6) in at least one bin;
* ``edge differ``: that fraction among the pixels of the edge columns (``window // 2`` at each
  side, ``2 * (window // 2) * h`` pixels per crop);
* ``outside``: pixels that differ outside the edge columns (the claim: none);
* ``max |diff|``: the largest difference of one bin;
* ``max TV``: the largest total variation ``0.5 * sum_d |p_d - q_d|`` of one pixel (the
  targets need not sum to 1, so this is half their L1 distance);
* ``crops``: crops with at least one differing pixel, of all crops.

Usage::

    python benchmarks/adl_crop_table.py                 # 256x512, 128x256, 64x128; 50 crops each
    python benchmarks/adl_crop_table.py --quick         # seconds: quarter resolution, 3 small crops
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # the working tree's package, even if another copy is installed
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # _machine

import torch  # noqa: E402
from _machine import machine_line  # noqa: E402

from midas_loss import ADLTarget, render_mixture  # noqa: E402
from midas_loss.toy.motorcycle import load_motorcycle  # noqa: E402


def _size(text: str) -> tuple[int, int]:
    h, sep, w = text.partition("x")
    if not sep or not h.isdigit() or not w.isdigit():
        raise argparse.ArgumentTypeError(f"expected a size HxW such as 256x512, got {text!r}")
    return int(h), int(w)


def compare(
    label: torch.Tensor,
    full: torch.Tensor,
    target: ADLTarget,
    crop: tuple[int, int, int, int],
    tol: float,
) -> dict[str, float]:
    """The comparison of one crop ``(top, left, h, w)``: counts and largest differences.

    Shape:
        - label: (H, W)
        - full: (K, 3, H, W), the full label's target
    """
    top, left, h, w = crop
    num_bins = int(target.num_bins or 0)
    edge = target.window // 2
    cached = full[..., top : top + h, left : left + w]
    own = target(None, label[None, top : top + h, left : left + w])[0]
    p = render_mixture(cached[None], num_bins, normalize=False)[0]
    q = render_mixture(own[None], num_bins, normalize=False)[0]
    diff = (p - q).abs()  # (D, h, w)
    differs = (diff > tol).any(0)  # (h, w)
    at_edge = torch.zeros(w, dtype=torch.bool)
    at_edge[:edge] = True
    at_edge[w - edge :] = True
    return {
        "pixels": h * w,
        "differ": int(differs.sum()),
        "edge_pixels": int(at_edge.sum()) * h,
        "edge_differ": int(differs[:, at_edge].sum()),
        "outside": int(differs[:, ~at_edge].sum()),
        "max_diff": float(diff.max()),
        "max_tv": float(0.5 * diff.sum(0).max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=_size, default=[(256, 512), (128, 256), (64, 128)])
    ap.add_argument("--crops", type=int, default=50, help="random crops per size")
    ap.add_argument("--bins", type=int, default=192, help="D")
    ap.add_argument("--tol", type=float, default=1e-6, help="a bin differs by more than this")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--resolution", choices=("full", "half", "quarter"), default="full")
    ap.add_argument("--quick", action="store_true", help="quarter resolution, 3 crops of 32x64 and 16x48")
    args = ap.parse_args()
    if args.quick:
        args.resolution, args.crops, args.sizes = "quarter", 3, [(32, 64), (16, 48)]
    torch.set_num_threads(args.threads)
    label = load_motorcycle(args.resolution).disparity
    height, width = label.shape
    for h, w in args.sizes:
        if h > height or w > width:
            raise SystemExit(f"--sizes: expected crops within the {height}x{width} label, got {h}x{w}")
    target = ADLTarget(num_bins=args.bins)
    t0 = time.perf_counter()
    full = target(None, label[None])[0]
    full_s = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(args.seed)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(machine_line(args.threads) + f"; load {load:.1f}")
    valid = torch.isfinite(label) & (label > 0) & (label < args.bins)
    print(
        f"label: Middlebury 2014 Motorcycle (scikit-image), {args.resolution} resolution "
        f"{height}x{width}, {float(valid.float().mean()):.1%} valid; D = {args.bins}; "
        f"ADLTarget(num_bins={args.bins}) (window {target.window}, edge columns "
        f"{target.window // 2} per side); {args.crops} random crops per size (seed {args.seed}); "
        f"rendered with normalize=False; a pixel differs when a bin differs by > {args.tol:g}; "
        f"full-label target {full_s:.1f} s"
    )
    print()
    print("| crop | differ | edge differ | outside | max \\|diff\\| | max TV | crops |")
    print("|---|---|---|---|---|---|---|")
    for h, w in args.sizes:
        rows = []
        for _ in range(args.crops):
            top = int(torch.randint(0, height - h + 1, (1,), generator=gen))
            left = int(torch.randint(0, width - w + 1, (1,), generator=gen))
            rows.append(compare(label, full, target, (top, left, h, w), args.tol))
        total = sum(r["pixels"] for r in rows)
        edge = sum(r["edge_pixels"] for r in rows)
        print(
            f"| {h}x{w} | {sum(r['differ'] for r in rows) / total:.3%} "
            f"| {sum(r['edge_differ'] for r in rows) / edge:.2%} "
            f"| {sum(r['outside'] for r in rows)} "
            f"| {max(r['max_diff'] for r in rows):.3g} "
            f"| {max(r['max_tv'] for r in rows):.3g} "
            f"| {sum(r['differ'] > 0 for r in rows)}/{len(rows)} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
