"""A value head over the observation context (PPO's critic)."""

from __future__ import annotations

import torch
from torch import nn


class ValueHead(nn.Module):
    """V(o) from the pooled context [B, W]; reads the context detached by default, so the critic
    does not reshape the policy's features (as RLinf does for pi0's value head)."""

    def __init__(self, context_dim: int, hidden: int = 256, *, detach_context: bool = True) -> None:
        super().__init__()
        self.detach_context = detach_context
        self.net = nn.Sequential(
            nn.Linear(context_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 1)
        )

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.net(pooled.detach() if self.detach_context else pooled).squeeze(-1)
