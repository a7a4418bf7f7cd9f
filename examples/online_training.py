"""MIDAS targets built in a custom training loop (``OnlineTarget``), with the per-sample scale
augmentation that a target cache cannot follow; about 35 s on 2 CPU cores.

1. Two toy members (``TinyStereoNet``) are pre-trained briefly with the uni-modal Laplacian CE
   (b = 0.8), as the paper pre-trains its ensemble.
2. Each student step draws toy pairs, scales each pair by its own factor (images resized,
   disparity resized and multiplied by the factor), then picks a random crop in each scaled
   pair. The scaled pairs differ in size, so they go to ``OnlineTarget`` as two sequences of
   images with one crop each. The members run on a window around each crop, and the result
   is the MIDAS target of exactly what the student sees.
3. The student trains on the crops with ``MixtureLaplacianCE``, and is scored with DME on
   held-out pairs against the same student trained with ``LaplacianCE`` on the label alone.

Run: ``python examples/online_training.py [--steps 80] [--members 2]``
"""

from __future__ import annotations

import argparse
import random
import time

import torch
import torch.nn.functional as F

from midas_loss import DME, MidasTarget, MixtureLaplacianCE, OnlineTarget
from midas_loss.losses import LaplacianCE
from midas_loss.toy import SceneConfig, TinyStereoNet, make_pair

D = 32
SIZE = (64, 128)
CROP = (32, 64)


def pairs(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` toy pairs (images in [0, 1]) and their disparity, (n, 3, H, W) and (n, H, W)."""
    cfg = SceneConfig(height=SIZE[0], width=SIZE[1], disp_range=(2.0, D * 0.6))
    ps = [make_pair(seed + i, cfg, occlusion=False) for i in range(n)]
    return (torch.stack([p.left for p in ps]), torch.stack([p.right for p in ps]),
            torch.stack([torch.as_tensor(p.disparity) for p in ps]))


def scaled(left: torch.Tensor, right: torch.Tensor, disp: torch.Tensor, factor: float) -> tuple[torch.Tensor, ...]:
    """One pair scaled by ``factor``: bilinear images, nearest disparity times the factor."""
    h, w = round(left.shape[-2] * factor), round(left.shape[-1] * factor)
    resize = lambda x: F.interpolate(x[None], size=(h, w), mode="bilinear", align_corners=False)[0]  # noqa: E731
    d = F.interpolate(disp[None, None], size=(h, w), mode="nearest")[0, 0] * factor
    return resize(left), resize(right), d


def pretrain_member(seed: int, steps: int) -> torch.nn.Module:
    net = TinyStereoNet(D, width=16, seed=seed).train()
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    ce = LaplacianCE(D, from_logits=True)
    for s in range(steps):
        left, right, disp = pairs(4, 1000 * (seed + 1) + 4 * s)
        _, logits = net(left, right, return_logits=True)
        loss = ce(logits, disp)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return net.eval()


def train_student(online: OnlineTarget | None, steps: int, batch: int, seed: int) -> torch.nn.Module:
    """The student on scaled, cropped pairs: MIDAS targets built now (``online``) or the label
    with LaplacianCE (None)."""
    rng = random.Random(seed)
    net = TinyStereoNet(D, seed=seed).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    mixture, laplace = MixtureLaplacianCE(D, from_logits=True), LaplacianCE(D, from_logits=True)
    h, w = CROP
    for s in range(steps):
        left, right, disp = pairs(batch, 50_000 + batch * s)
        lefts, rights, crops, cl, cr, cd = [], [], [], [], [], []
        for i in range(batch):
            sl, sr, sd = scaled(left[i], right[i], disp[i], rng.uniform(0.7, 1.3))
            y0, x0 = rng.randrange(sl.shape[-2] - h + 1), rng.randrange(sl.shape[-1] - w + 1)
            lefts.append(sl)
            rights.append(sr)
            crops.append((y0, x0, h, w))
            cl.append(sl[:, y0 : y0 + h, x0 : x0 + w])
            cr.append(sr[:, y0 : y0 + h, x0 : x0 + w])
            cd.append(sd[y0 : y0 + h, x0 : x0 + w])
        cl_t, cr_t, cd_t = torch.stack(cl), torch.stack(cr), torch.stack(cd)
        valid = (cd_t > 0) & (cd_t < D)
        _, logits = net(cl_t, cr_t, return_logits=True)
        if online is None:
            loss = laplace(logits, cd_t, valid)
        else:  # the scaled pairs differ in size: two sequences of images, one crop each
            loss = mixture(logits, online(lefts, rights, cd_t, crops), cd_t, valid)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return net.eval()


def epe(net: torch.nn.Module, n: int) -> float:
    left, right, disp = pairs(n, 90_000)
    with torch.inference_mode():
        pred = DME()(net(left, right))
    valid = (disp > 0) & (disp < D)
    return float((pred - disp).abs()[valid].mean())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--members", type=int, default=2, help="ensemble members")
    ap.add_argument("--member-steps", type=int, default=40, help="pre-training steps of each member")
    ap.add_argument("--steps", type=int, default=80, help="student steps")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--margin", type=int, default=8, help="OnlineTarget's window margin")
    ap.add_argument("--eval", type=int, default=8, help="held-out pairs")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    start = time.perf_counter()
    members = [pretrain_member(i, args.member_steps) for i in range(args.members)]
    print(f"{args.members} members pre-trained with LaplacianCE ({time.perf_counter() - start:.0f} s)")
    online = OnlineTarget(members, num_bins=D, target=MidasTarget(), margin=args.margin, pad_to=8)
    t0 = time.perf_counter()
    midas = train_student(online, args.steps, args.batch, seed=1)
    t1 = time.perf_counter()
    label = train_student(None, args.steps, args.batch, seed=1)
    t2 = time.perf_counter()
    print(f"student with online MIDAS targets: {args.steps} steps in {t1 - t0:.0f} s, "
          f"held-out EPE (DME) {epe(midas, args.eval):.3f} px")
    print(f"student with LaplacianCE on the label: {args.steps} steps in {t2 - t1:.0f} s, "
          f"held-out EPE (DME) {epe(label, args.eval):.3f} px")
    print("(scale augmentation 0.7-1.3 per sample: with a cache the targets could not follow it)")


if __name__ == "__main__":
    main()
