"""A small convolutional encoder for RGB observations (one feature token per image)."""

from __future__ import annotations

import itertools

import torch
from torch import nn


class ImageEncoder(nn.Module):
    """uint8 [B, H, W, 3] -> [B, width]; four stride-2 convolutions and a spatial mean."""

    def __init__(self, width: int, image_size: int = 64) -> None:
        super().__init__()
        self.image_size = image_size
        chans = (3, 32, 64, 128, 128)
        layers: list[nn.Module] = []
        for cin, cout in itertools.pairwise(chans):
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(8, cout), nn.GELU()]
        self.conv = nn.Sequential(*layers)
        self.proj = nn.Linear(chans[-1], width)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be [B, H, W, 3], got {list(rgb.shape)}")
        x = rgb.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        return self.proj(self.conv(x).mean(dim=(2, 3)))
