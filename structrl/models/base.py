"""The flow-model contract: the adapter boundary for any flow-matching policy (VLA or small).

A model exposes
- `encode(obs) -> ctx`: observation features, computed once per chunk and reused by every
  denoising step: a tensor [B, K, context_dim] for the small decoder, or for a VLA an object
  holding the VLM prefix's KV cache (`Context`: what samplers read of it is its batch);
- `velocity(x_t [B,C,D], t [B] or 0-d, ctx) -> (v [B,C,D], h [B,C,d_h])`: the velocity and the
  decoder's hidden per chunk position (h feeds the structured-noise head); samplers pass one
  0-d time for the whole batch (an adapter that needs rows can `t.expand(B)`), training passes
  a time per row;
- `chunk_size`, `action_dim`, `action_groups`, `hidden_dim`, and `context_dim` (the width of
  `pooled(ctx)`, read by value heads); `critic_features(ctx)` [B, critic_dim] for AWAC's critic
  (`pooled` unless a family says otherwise) and `context_frozen` (a context encoded without
  gradients serves a training step too);
- `image_size`: the side of the square RGB images `encode` reads (None: it reads the state only);
- `state_dim`: the width of the normalised state `encode` reads; a model trained on several tasks
  has its widest task's, and `structrl.acting.model_input` zero-pads a narrower task's state;
- `config`: the family's config (a frozen dataclass with `to_dict()`), from which the model
  registry (`structrl.models.registry`) builds the model again; checkpoints store it.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeAlias

import torch
from torch import nn

from structrl.envs.groups import ActionGroups


class BatchContext(Protocol):
    """A context that is not one tensor (e.g. a VLA's prefix KV cache). Samplers read only its
    batch: `shape[0]` (the batch size), `device`, rows `ctx[rows]`, `repeat_interleave(n, dim=0)`."""

    @property
    def shape(self) -> torch.Size: ...

    @property
    def device(self) -> torch.device: ...

    def __getitem__(self, rows: Any) -> BatchContext: ...

    def repeat_interleave(self, repeats: int, dim: int = 0) -> BatchContext: ...


Context: TypeAlias = torch.Tensor | BatchContext


@dataclass
class Observation:
    """A batch of observations: normalised state [B, S] and/or RGB images [B, H, W, 3] uint8;
    a VLA reads named cameras (`images`, each [B, H, W, 3] uint8) and a task instruction
    (`prompt`: one string for the batch or one per row)."""

    state: torch.Tensor | None = None
    rgb: torch.Tensor | None = None
    images: dict[str, torch.Tensor] | None = None
    prompt: str | Sequence[str] | None = None

    @property
    def batch_size(self) -> int:
        x = self.state if self.state is not None else self.rgb
        if x is None and self.images:
            x = next(iter(self.images.values()))
        if x is None:
            raise ValueError("an observation needs a state, an rgb or an images tensor")
        return x.shape[0]

    def rows(self, index: slice | torch.Tensor) -> Observation:
        """The observations of rows `index` (a slice, or a 1-D tensor of row numbers) of the batch
        (a prompt for the whole batch stays one)."""
        prompt = self.prompt
        if prompt is not None and not isinstance(prompt, str):
            prompt = list(prompt)[index] if isinstance(index, slice) else [prompt[i] for i in index.tolist()]
        return Observation(
            state=None if self.state is None else self.state[index],
            rgb=None if self.rgb is None else self.rgb[index],
            images=None if self.images is None else {k: v[index] for k, v in self.images.items()},
            prompt=prompt,
        )

    def to(self, device: torch.device | str) -> Observation:
        return Observation(
            state=None if self.state is None else self.state.to(device),
            rgb=None if self.rgb is None else self.rgb.to(device),
            images=None if self.images is None else {k: v.to(device) for k, v in self.images.items()},
            prompt=self.prompt,
        )


class FlowModel(nn.Module, abc.ABC):
    """Abstract flow policy. Subclasses set the attributes below in `__init__`."""

    chunk_size: int
    action_dim: int
    hidden_dim: int
    context_dim: int
    action_groups: ActionGroups
    image_size: int | None = None
    state_dim: int | None = None
    config: Any

    @abc.abstractmethod
    def encode(self, obs: Observation) -> Context:
        """The observation's context: tokens [B, K, context_dim], or a `BatchContext`."""

    @abc.abstractmethod
    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx: Context) -> tuple[torch.Tensor, torch.Tensor]:
        """(v [B,C,D], h [B,C,hidden_dim]) at noised chunk x_t and flow time t: [B] per row, or
        0-d for one time shared by the batch."""

    def pooled(self, ctx: Context) -> torch.Tensor:
        """A single feature vector [B, context_dim] per observation (value heads read this); this
        default is for token contexts, a family with another context overrides it."""
        return ctx.mean(dim=1)

    @property
    def critic_dim(self) -> int:
        """The width of `critic_features`."""
        return self.context_dim

    def critic_features(self, ctx: Context) -> torch.Tensor:
        """The observation features [B, critic_dim] an AWAC critic reads (computed without gradients):
        `pooled(ctx)` by default; a VLA's pooled VLM prefix."""
        return self.pooled(ctx)

    @property
    def context_frozen(self) -> bool:
        """Whether no trainable parameter takes part in the context `velocity` reads, so that a
        context encoded without gradients serves a training step too (a VLA with a frozen VLM).
        False by default: the small decoder's encoder trains."""
        return False

    def encode_prefix(self, obs: Observation) -> Context:
        """The part of `encode` that, with `context_frozen`, reads frozen weights only (a VLA's VLM
        prefix): a learner may compute it once per batch and complete it with `finish_context`
        at every step (`encode(obs)` is `finish_context(encode_prefix(obs))`). Default: all of it."""
        return self.encode(obs)

    def finish_context(self, ctx: Context) -> Context:
        """`encode_prefix`'s context completed by the trainable weights (default: as it is)."""
        return ctx

    def prefix_bytes_per_row(self) -> int | None:
        """Bytes of one row of `encode_prefix`'s context, from the shapes (None: not computed)."""
        return None
