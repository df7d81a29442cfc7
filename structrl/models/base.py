"""The flow-model contract: the adapter boundary for any flow-matching policy (VLA or small).

A model exposes
- `encode(obs) -> ctx`: observation features, computed once per chunk and reused by every
  denoising step (for a VLA, the VLM prefix / KV cache);
- `velocity(x_t [B,C,D], t [B] or 0-d, ctx) -> (v [B,C,D], h [B,C,d_h])`: the velocity and the
  decoder's hidden per chunk position (h feeds the structured-noise head); samplers pass one
  0-d time for the whole batch (an adapter that needs rows can `t.expand(B)`), training passes
  a time per row;
- `chunk_size`, `action_dim`, `action_groups`, `hidden_dim`, and `context_dim` (the width of
  `pooled(ctx)`, read by value heads and critics);
- `image_size`: the side of the square RGB images `encode` reads (None: it reads the state only);
- `config`: the family's config (a frozen dataclass with `to_dict()`), from which the model
  registry (`structrl.models.registry`) builds the model again; checkpoints store it.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from structrl.envs.groups import ActionGroups


@dataclass
class Observation:
    """A batch of observations: normalised state [B, S] and/or RGB images [B, H, W, 3] uint8."""

    state: torch.Tensor | None = None
    rgb: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        x = self.state if self.state is not None else self.rgb
        if x is None:
            raise ValueError("an observation needs a state or an rgb tensor")
        return x.shape[0]

    def to(self, device: torch.device | str) -> Observation:
        return Observation(
            state=None if self.state is None else self.state.to(device),
            rgb=None if self.rgb is None else self.rgb.to(device),
        )


class FlowModel(nn.Module, abc.ABC):
    """Abstract flow policy. Subclasses set the attributes below in `__init__`."""

    chunk_size: int
    action_dim: int
    hidden_dim: int
    context_dim: int
    action_groups: ActionGroups
    image_size: int | None = None
    config: Any

    @abc.abstractmethod
    def encode(self, obs: Observation) -> torch.Tensor:
        """Context tokens [B, K, context_dim] for the observation."""

    @abc.abstractmethod
    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(v [B,C,D], h [B,C,hidden_dim]) at noised chunk x_t and flow time t: [B] per row, or
        0-d for one time shared by the batch."""

    def pooled(self, ctx: torch.Tensor) -> torch.Tensor:
        """A single feature vector [B, context_dim] per observation (value heads read this)."""
        return ctx.mean(dim=1)
