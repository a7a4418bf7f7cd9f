"""Stand-in ensemble members that the online-target tests share."""

from __future__ import annotations

import torch
from torch import nn


class ConvMember(nn.Module):
    """A fixed random 3x3 convolution of both images, softmax over ``num_bins`` bins
    (autocast-eligible).

    Shape:
        - left, right: (B, 3, H, W)
        - output: (B, num_bins, H, W)
    """

    def __init__(self, seed: int, num_bins: int) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.conv = nn.Conv2d(6, num_bins, 3, padding=1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return (self.conv(torch.cat((left, right), 1)) * 3.0).softmax(1)
