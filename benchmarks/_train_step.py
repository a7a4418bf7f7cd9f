"""One training step of the toy network, shared by ``bench_toy`` and ``toy_table`` (private helper)."""

from __future__ import annotations

from collections.abc import Callable

import torch


def make_step(
    net: torch.nn.Module,
    opt: torch.optim.Optimizer,
    left: torch.Tensor,
    right: torch.Tensor,
    target: torch.Tensor,
) -> Callable[[], None]:
    """A closure running forward, a cross-entropy on the integer ``target`` bins, backward and
    the optimiser step.

    Shape:
        - left, right: (B, 3, H, W)
        - target: (B, 1, H, W), int64 bins
    """

    def step() -> None:
        _, logits = net(left, right, return_logits=True)
        loss = -torch.log_softmax(logits, 1).gather(1, target).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step
