"""Synthetic 'network-like' probability volumes for benchmarks and studies (private helper)."""

from __future__ import annotations

import torch

#: (H, W) of the noisy-volume benchmarks (bench_target, bench_official).
SIZES = {"128x256": (128, 256), "256x512": (256, 512)}


def noisy_volume(
    b: int, d: int, h: int, w: int, *, seed: int = 0, floor: float = 0.05, roughness: float = 1.0
) -> torch.Tensor:
    """A two-surface Laplacian mixture (main surface + weaker 'ghost') over a rough floor.

    ``(1 - floor) * peaks + floor * softmax(roughness * N(0, 1))``. The defaults make the
    literal Algorithm 1 find more than 5 modes in nearly every pixel (median 10, max ~19 at
    D = 192), like noisy real volumes; ``floor=0.2, roughness=0.5`` gives
    a median of ~74 and up to ~90 modes.
    """
    g = torch.Generator().manual_seed(seed)
    bins = torch.arange(d, dtype=torch.float32).view(1, d, 1, 1)
    main = torch.rand(b, 1, h, w, generator=g) * (d - 1)
    ghost = torch.rand(b, 1, h, w, generator=g) * (d - 1)
    peaks = torch.softmax(torch.logaddexp(-(bins - main).abs() / 1.2, -(bins - ghost).abs() / 2.0 - 1.5), 1)
    rough = torch.softmax(roughness * torch.randn(b, d, h, w, generator=g), 1)
    return (1 - floor) * peaks + floor * rough


def ensemble(m: int, b: int, d: int, h: int, w: int, **kw) -> tuple[list[torch.Tensor], torch.Tensor]:
    """M members that share the main surface (each with its own jitter) and a label near it."""
    g = torch.Generator().manual_seed(1000 + m)
    members = [noisy_volume(b, d, h, w, seed=0, **kw)]
    base = members[0]
    for i in range(1, m):
        shift = int(torch.randint(-2, 3, (1,), generator=g))
        members.append(0.5 * torch.roll(base, shift, 1) + 0.5 * noisy_volume(b, d, h, w, seed=i, **kw))
    label = base.argmax(1).float()
    label = label + 0.3 * torch.randn(label.shape, generator=g)
    return members, label.clamp(0, d - 1)
