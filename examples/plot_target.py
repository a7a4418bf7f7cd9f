"""The paper's Figures 2 and 3 for one pixel of real data: how a MIDAS target is built.

    python examples/plot_target.py --checkpoints midas_demo/checkpoints   # the mini-pipeline's ensemble
    python examples/plot_target.py                                         # trains a small ensemble first (~1-3 min)

Data: the Middlebury 2014 Motorcycle pair that scikit-image ships, at half resolution (D = 48),
and an ensemble of toy networks (``TinyStereoNet``, trained on procedural scenes with
``LaplacianCE``): the members of ``python examples/mini_pipeline.py`` when ``--checkpoints``
points at them, else a small ensemble trained here. Real networks would do the same; these
are the ones a CPU can train.

The pixel: ``--pixel ROW COL``, or by default the pixel (with ground truth) whose target is most
evenly split between the label's cluster and other clusters, among those where DBSCAN marks
some member mode as noise: a pixel where both the "dark knowledge" and the filtering show.

Figures (PNG, needs matplotlib: ``pip install 'midas-loss[plot]'``):

1. ``target_fig2.png``: each member's distribution at the pixel, and the fused mixture target
   against the uni-modal Laplacian target ``(w=1, mu=label, b=0.8)`` (paper Fig. 2).
2. ``target_fig3.png``: every member's modes (Algorithm 1) as points in (mu, w), marker size ~ b,
   coloured by DBSCAN cluster (the label point is the star; crosses are noise, dropped by
   biased-knowledge filtering), and the targets with and without the filtering (paper Fig. 3).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from typing import Any

import numpy as np
import torch

from midas_loss import DEFAULT_MAX_MODES, count_modes, find_modes, midas_target
from midas_loss.core.masks import valid_disparity
from midas_loss.losses import LaplacianCE
from midas_loss.mixture import render_mixture
from midas_loss.toy import SceneConfig, TinyStereoNet, load_motorcycle, make_pair
from midas_loss.toy.training import load_members

RADIUS, MIN_PTS, LABEL_SCALE = 3.0, 2, 0.8  # MidasTarget's paper defaults


def train_ensemble(
    num_bins: int, steps: int, width: int, seeds: int, batch: int
) -> list[torch.nn.Module]:
    """A small ensemble (gwc and concat, ``seeds`` each) pre-trained with LaplacianCE on toy scenes."""
    cfg = SceneConfig(height=64, width=128, disp_range=(2.0, num_bins - 4.0))
    loss_fn = LaplacianCE(num_bins, from_logits=True)
    members = []
    for arch in ("gwc", "concat"):
        for seed in range(seeds):
            net = TinyStereoNet(num_bins, width, arch=arch, seed=100 + seed)
            opt = torch.optim.Adam(net.parameters(), lr=2e-3)
            for step in range(steps):
                pairs = [make_pair(10_000 * seed + batch * step + i, cfg) for i in range(batch)]
                left = torch.stack([p.left for p in pairs])
                right = torch.stack([p.right for p in pairs])
                disp = torch.stack([p.disparity for p in pairs])
                _prob, logits = net(left, right, return_logits=True)
                loss = loss_fn(logits, disp)
                opt.zero_grad()
                loss.backward()
                opt.step()
            print(f"trained member {arch}-{seed}: {steps} steps, last loss {loss.item():.3f}")
            members.append(net.eval())
    return members


def dbscan_labels(mu: np.ndarray) -> np.ndarray:
    """scikit-learn's DBSCAN along mu (the rule ``cluster_modes`` implements), for the plot."""
    from sklearn.cluster import DBSCAN

    return DBSCAN(eps=RADIUS, min_samples=MIN_PTS).fit(mu[:, None]).labels_


def same_modes(a: np.ndarray, b: np.ndarray, atol: float = 2e-3) -> bool:
    """Whether two sets of (w, mu, b) rows are equal up to order (compared sorted by mu)."""
    if a.shape != b.shape:
        return False
    return bool(np.allclose(a[np.argsort(a[:, 1])], b[np.argsort(b[:, 1])], atol=atol))


def choose_pixel(
    params: torch.Tensor, params_nf: torch.Tensor, gt: torch.Tensor
) -> tuple[int, int]:
    """The valid pixel whose target is most evenly split between the label cluster and the
    other clusters (share s of the label cluster: maximise s * (1 - s)), among the pixels
    where DBSCAN marks some member mode as noise."""
    w, w_nf = params[0, :, 0], params_nf[0, :, 0]
    share = w[0] / w.sum(0).clamp_min(1e-12)
    balance = share * (1 - share)
    has_noise = (w_nf > 0).sum(0) > (w > 0).sum(0)
    valid = valid_disparity(gt)
    score = torch.where(valid & has_noise, balance, torch.full_like(balance, -1.0))
    if not bool((score >= 0).any()):  # no noise anywhere: fall back to the most balanced pixel
        score = torch.where(valid, balance, torch.full_like(balance, -1.0))
    idx = int(score.flatten().argmax())
    return idx // gt.shape[1], idx % gt.shape[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--checkpoints", default=None, help="folder with member_*.pt of the mini-pipeline"
    )
    ap.add_argument(
        "--pixel",
        type=int,
        nargs=2,
        default=None,
        metavar=("ROW", "COL"),
        help="pixel of the half-resolution image (default: chosen, see above)",
    )
    ap.add_argument("--out", default="plots", help="folder for the PNG files")
    ap.add_argument(
        "--train-steps", type=int, default=150, help="without --checkpoints: steps per member"
    )
    ap.add_argument("--width", type=int, default=16, help="without --checkpoints: network width")
    ap.add_argument(
        "--seeds", type=int, default=2, help="without --checkpoints: seeds per architecture"
    )
    ap.add_argument("--batch", type=int, default=4, help="without --checkpoints: batch size")
    ap.add_argument(
        "--crop",
        type=int,
        nargs=4,
        default=None,
        metavar=("TOP", "LEFT", "H", "W"),
        help="evaluate the members on a crop of the image only (faster)",
    )
    args = ap.parse_args(argv)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("this example needs matplotlib: pip install 'midas-loss[plot]'", file=sys.stderr)
        return 1

    num_bins = 48
    if args.checkpoints:
        paths = sorted(glob.glob(os.path.join(args.checkpoints, "member_*.pt")))
        if not paths:
            print(f"--checkpoints: no member_*.pt in {args.checkpoints}", file=sys.stderr)
            return 2
        members = load_members(paths)
        names = [os.path.basename(p)[len("member_") : -3] for p in paths]
    else:
        members = train_ensemble(num_bins, args.train_steps, args.width, args.seeds, args.batch)
        names = [f"{a}-{s}" for a in ("gwc", "concat") for s in range(args.seeds)]

    pair = load_motorcycle("half")
    left, right, gt = pair.left[None], pair.right[None], pair.disparity[None]
    if args.crop is not None:
        t, lft, h, w = args.crop
        left, right = left[..., t : t + h, lft : lft + w], right[..., t : t + h, lft : lft + w]
        gt = gt[:, t : t + h, lft : lft + w]
    with torch.no_grad():
        vols = [m(left, right) for m in members]
    params = midas_target(vols, gt)
    params_nf = midas_target(vols, gt, drop_noise=False)
    if args.pixel is None:
        y, x = choose_pixel(params, params_nf, gt[0])
    else:
        y, x = args.pixel
        if not (0 <= y < gt.shape[1] and 0 <= x < gt.shape[2]):
            print(
                f"--pixel: expected inside {gt.shape[1]}x{gt.shape[2]}, got {y} {x}",
                file=sys.stderr,
            )
            return 2
    label = float(gt[0, y, x])
    print(
        f"pixel ({y}, {x}), label disparity {label:.2f}"
        + ("" if np.isfinite(label) else " (no ground truth)")
    )

    # The pieces at that pixel.
    d = np.arange(num_bins)
    curves = [v[0, :, y, x].numpy() for v in vols]
    # the modes MidasTarget used: the max_modes strongest of each member (extraction order)
    modes = [
        find_modes(v[..., y : y + 1, x : x + 1], max_modes=DEFAULT_MAX_MODES)[0, :, :, 0, 0].numpy()
        for v in vols
    ]
    total = [int(count_modes(v[..., y : y + 1, x : x + 1])) for v in vols]
    print(
        f"modes per member (Algorithm 1): {total}; the target keeps the {DEFAULT_MAX_MODES} "
        "strongest of each (DEFAULT_MAX_MODES)"
    )
    points = [(i, *m) for i, mm in enumerate(modes) for m in mm if m[0] > 0]
    pts = np.array([p[1:] for p in points] + [[1.0, label, LABEL_SCALE]])  # label point last
    owner = [p[0] for p in points] + [-1]
    labels = dbscan_labels(pts[:, 1])
    fused = params[0, :, :, y, x].numpy()
    print("member modes (w, mu, b), DBSCAN cluster (-1 = noise):")
    for (w, mu, b), o, lab in zip(pts, owner, labels, strict=True):
        who = "label" if o < 0 else names[o]
        print(f"  {who:>12}: w={w:.3f} mu={mu:6.2f} b={b:.2f} -> {lab}")
    print(
        "fused target (w, mu, b):",
        ", ".join(f"({w:.3f}, {mu:.2f}, {b:.2f})" for w, mu, b in fused if w > 0),
    )
    # cross-check: the means of scikit-learn's clusters are cluster_modes's fused modes
    ref = [pts[labels == c].mean(0) for c in set(labels.tolist()) if c not in (-1, labels[-1])]
    agree = same_modes(np.array(ref).reshape(-1, 3), fused[1:][fused[1:, 0] > 0])
    print(f"non-label clusters agree with scikit-learn's DBSCAN: {agree}")

    target = render_mixture(params[..., y : y + 1, x : x + 1], num_bins)[0, :, 0, 0].numpy()
    target_nf = render_mixture(params_nf[..., y : y + 1, x : x + 1], num_bins)[0, :, 0, 0].numpy()
    uni = torch.zeros(1, 1, 3, 1, 1)
    uni[0, 0, 0], uni[0, 0, 1], uni[0, 0, 2] = 1.0, label, LABEL_SCALE
    unimodal = render_mixture(uni, num_bins)[0, :, 0, 0].numpy()

    os.makedirs(args.out, exist_ok=True)
    colors = plt.get_cmap("tab10")

    def save(fig: Any, name: str) -> str:
        fig.suptitle(f"Motorcycle (half resolution), pixel ({y}, {x})")
        fig.tight_layout()
        path = os.path.join(args.out, name)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path

    # Figure 2: member distributions; fused vs uni-modal target.
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    for i, c in enumerate(curves):
        a1.plot(d, c, color=colors(i), lw=1.4, label=f"member {names[i]}")
    a1.axvline(label, color="k", ls="--", lw=1, label=f"label {label:.1f}")
    a1.set(title="ensemble members' distributions", xlabel="disparity (bins)", ylabel="probability")
    a1.legend(fontsize=8)
    a2.bar(d, unimodal, width=0.9, color="0.75", label="uni-modal Laplacian (b = 0.8)")
    a2.plot(d, target, "o-", color="C3", ms=3, lw=1.4, label="MIDAS mixture target")
    a2.axvline(label, color="k", ls="--", lw=1)
    a2.set(title="target distributions", xlabel="disparity (bins)", ylabel="probability")
    a2.legend(fontsize=8)
    p2 = save(fig, "target_fig2.png")

    # Figure 3: modes in (mu, w), clusters and noise; with and without filtering.
    fig, (b1, b2) = plt.subplots(1, 2, figsize=(11, 3.8))
    cluster_ids = sorted(c for c in set(labels.tolist()) if c >= 0)
    for (w, mu, b), o, lab in zip(pts, owner, labels, strict=True):
        size = 30 + 120 * min(b, 3.0)
        if o < 0:
            b1.scatter(mu, w, s=size, marker="*", color="k", zorder=3)
        elif lab < 0:
            b1.scatter(mu, w, s=size, marker="x", color="0.4", zorder=2)
        else:
            b1.scatter(
                mu,
                w,
                s=size,
                color=colors(2 + cluster_ids.index(lab)),
                alpha=0.7,
                edgecolor="k",
                lw=0.5,
                zorder=2,
            )
    for w, mu, _b in fused:
        if w > 0:
            b1.axvline(mu, color="0.8", lw=0.8, zorder=1)
    b1.scatter([], [], marker="*", color="k", label="label point")
    b1.scatter([], [], marker="x", color="0.4", label="noise (filtered out)")
    b1.scatter([], [], color="C2", label="clustered modes (colour = cluster)")
    b1.set(
        title="modes of all members: (mu, w), size ~ b",
        xlabel="mu (bins)",
        ylabel="w",
        xlim=(-1, num_bins),
    )
    b1.legend(fontsize=8)
    b2.plot(d, target, "o-", color="C3", ms=3, lw=1.4, label="MIDAS (noise dropped)")
    b2.plot(d, target_nf, "s--", color="C0", ms=3, lw=1.1, label="without filtering (noise kept)")
    b2.axvline(label, color="k", ls="--", lw=1)
    b2.set(title="biased-knowledge filtering", xlabel="disparity (bins)", ylabel="probability")
    b2.legend(fontsize=8)
    p3 = save(fig, "target_fig3.png")
    print(f"wrote {p2} and {p3}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
