"""Quickstart: a MIDAS target from a synthetic 3-member ensemble, in seconds on a CPU.

ensemble volumes -> ``MidasTarget`` (modes, DBSCAN fusion) -> ``MixtureLaplacianCE`` (a few
gradient steps of a stand-in "student": free logits) -> ``DME`` disparity.

Run: python examples/quickstart.py
"""

from __future__ import annotations

import argparse

import torch

from midas_loss import MidasTarget, find_modes
from midas_loss.estimators import DME, soft_argmin
from midas_loss.losses import MixtureLaplacianCE


def synthetic_ensemble(
    num_bins: int, height: int, width: int, seed: int
) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Three 'networks' that agree near the label and disagree about a second surface."""
    g = torch.Generator().manual_seed(seed)
    disp = 10 + 25 * torch.rand(1, height, width, generator=g)
    bins = torch.arange(num_bins, dtype=torch.float32).view(1, num_bins, 1, 1)
    members = []
    for k in range(3):
        bias = 0.6 * torch.randn(1, 1, height, width, generator=g)
        ghost = disp.unsqueeze(1) + 12 + 4 * k  # each member sees the occluder elsewhere
        logits = -(bins - disp.unsqueeze(1) - bias).abs() / 0.9
        logits = torch.logaddexp(logits, -(bins - ghost).abs() / 1.5 - 1.0 - 0.5 * k)
        members.append(torch.softmax(logits + 0.1 * torch.randn(logits.shape, generator=g), 1))
    return members, disp


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--bins", type=int, default=64)
    ap.add_argument("--size", type=int, nargs=2, default=(24, 32), metavar=("H", "W"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=30, help="gradient steps of the stand-in student")
    args = ap.parse_args(argv)
    members, disp = synthetic_ensemble(args.bins, *args.size, args.seed)
    y, x = args.size[0] // 2, args.size[1] // 2

    print(f"label disparity at pixel ({y}, {x}): {disp[0, y, x]:.2f}")
    for i, m in enumerate(members):
        modes = find_modes(m[:, :, y : y + 1, x : x + 1], max_modes=4)[0, :, :, 0, 0]
        shown = ", ".join(
            f"(w={w:.3f}, mu={mu:.2f}, b={b:.2f})" for w, mu, b in modes.tolist() if w > 0
        )
        print(f"member {i} modes: {shown}")

    target = MidasTarget()
    params = target(members, disp)
    print(f"target parameters: {tuple(params.shape)} (B, K, 3, H, W)")
    fused = params[0, :, :, y, x]
    for k, (w, mu, b) in enumerate(fused.tolist()):
        if w > 0:
            print(f"  cluster {k}{' (label)' if k == 0 else ''}: w={w:.3f} mu={mu:.2f} b={b:.2f}")

    # A stand-in student: free logits (B, D, H, W) trained with MIDAS's loss. A real network's
    # output goes here the same way (probabilities, or logits with from_logits=True).
    logits = torch.zeros(1, args.bins, *args.size, requires_grad=True)
    criterion = MixtureLaplacianCE(args.bins, from_logits=True)
    opt = torch.optim.Adam([logits], lr=0.5)
    for step in range(args.steps):
        loss = criterion(logits, params, disp)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step in (0, args.steps - 1):
            print(
                f"step {step:2d}: MixtureLaplacianCE = {loss.item():.4f}, |grad| = {logits.grad.norm():.2e}"
            )

    prob = torch.softmax(logits.detach(), 1)
    est = DME()(prob)
    err_dme = (est - disp).abs().mean().item()
    err_soft = (soft_argmin(prob) - disp).abs().mean().item()
    print(f"DME at pixel ({y}, {x}): {est[0, y, x]:.2f} (label {disp[0, y, x]:.2f})")
    print(
        f"mean |error| over the image: DME {err_dme:.3f} px, soft-argmin {err_soft:.3f} px "
        "(the target's second mode pulls the expectation)"
    )


if __name__ == "__main__":
    main()
