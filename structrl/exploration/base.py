"""The exploration-scheme contract: what a scheme stores per chunk (`Sampled`), what re-scoring
returns (`Evaluated`), the `ExplorationScheme` module every chain implements, and `Method`, the
registry entry (chain x noise law) a scheme is built from."""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from structrl.models.base import FlowModel
from structrl.rng import Generator


@dataclass
class Sampled:
    """What a rollout stores per chunk ([B, ...] tensors) so the learner can score it later.

    latent is the stored chain state x_{t_k} = states[latent_index] (k Euler steps from x1);
    action-space schemes replay n = T - k steps from it, Flow-SDE scores the transition from it
    to `target`, Flow-Noise (and random-depth replay) keep the whole `chain` [B, T+1, C, D].
    """

    action: torch.Tensor  # [B, C, D] executed chunk (unclipped)
    clean: torch.Tensor  # [B, C, D] the noise-free decoder output
    latent: torch.Tensor  # [B, C, D]
    latent_index: torch.Tensor  # [B] long
    log_prob: torch.Tensor  # [B] rollout log-prob
    sigma: torch.Tensor  # [B, C, D] noise scale used (0 where deterministic)
    target: torch.Tensor | None = None  # [B, C, D] Flow-SDE: the sampled next state
    chain: torch.Tensor | None = None  # [B, T+1, C, D]

    def index(self, idx: torch.Tensor) -> Sampled:
        pick = lambda x: None if x is None else x[idx]  # noqa: E731
        return Sampled(
            action=self.action[idx], clean=self.clean[idx], latent=self.latent[idx],
            latent_index=self.latent_index[idx], log_prob=self.log_prob[idx], sigma=self.sigma[idx],
            target=pick(self.target), chain=pick(self.chain),
        )  # fmt: skip

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensor fields (for serialisation); None fields are left out."""
        names = ("action", "clean", "latent", "latent_index", "log_prob", "sigma", "target", "chain")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


@dataclass
class Evaluated:
    log_prob: torch.Tensor  # [B], differentiable in the decoder and noise parameters
    sigma: torch.Tensor  # [B, C, D]
    rho: torch.Tensor | None = None  # [D]
    entropy: torch.Tensor | None = None  # [B] closed-form entropy of the noise, where defined


class ExplorationScheme(nn.Module, abc.ABC):
    """A policy's exploration, built from a method (`structrl.exploration.make_scheme`): its
    learnable noise parameters live in this module."""

    action_space: ClassVar[bool]  # noise added to the decoder's clean output (AWAC needs this)
    denoise_steps: int

    @abc.abstractmethod
    def sample(
        self, model: FlowModel, ctx: torch.Tensor, generator: Generator = None, *, explore: bool = True
    ) -> Sampled:
        """Sample executed chunks; explore=False returns the deterministic (noise-free) chunk.

        `generator` may be a `RowGenerators` when `row_separable` is True.
        """

    @abc.abstractmethod
    def evaluate(self, model: FlowModel, ctx: torch.Tensor, sampled: Sampled) -> Evaluated:
        """Re-score stored samples under the current parameters, with gradients."""

    def log_prob(self, model: FlowModel, ctx: torch.Tensor, sampled: Sampled) -> torch.Tensor:
        return self.evaluate(model, ctx, sampled).log_prob

    def row_separable(self, *, explore: bool) -> bool:
        """Whether `sample` draws only per-row noise (so it accepts `RowGenerators`)."""
        return True

    @classmethod
    @abc.abstractmethod
    def for_method(
        cls, model: FlowModel, method: Method, *, denoise_steps: int, sigma: float, **overrides
    ) -> ExplorationScheme:
        """This chain with `method`'s noise law at base scale `sigma` (a chain that sets its own
        scales ignores it); `overrides` set fields of the chain's config."""


def full_index(batch: int, value: int, device) -> torch.Tensor:
    """A [B] long tensor of one chain index for every row."""
    return torch.full((batch,), value, dtype=torch.long, device=device)


def per_group(
    keys: torch.Tensor, fn: Callable[[int, torch.Tensor | None], tuple[torch.Tensor, ...]]
) -> tuple[torch.Tensor, ...]:
    """Apply `fn(key, rows)` to each group of rows that share a key (keys [B]) and put its [rows, ...]
    outputs back in row order. `rows` is None when one group holds the whole batch: `fn` then
    reads the batch as it is and its outputs are returned unchanged."""
    values = torch.unique(keys).tolist()
    if len(values) == 1:
        return fn(int(values[0]), None)
    out: list[torch.Tensor] | None = None
    for key in values:
        rows = (keys == key).nonzero(as_tuple=True)[0]
        part = fn(int(key), rows)
        if out is None:
            out = [p.new_empty(len(keys), *p.shape[1:]) for p in part]
        out = [o.index_put((rows,), p) for o, p in zip(out, part, strict=True)]
    assert out is not None
    return tuple(out)


LAWS = ("structured", "gaussian")


@dataclass(frozen=True)
class Method:
    """One exploration method: a chain (the scheme class: how the denoising runs and where the
    noise enters) x a noise law ("structured": AR(1) along the chunk with per-group scales;
    "gaussian": i.i.d.). `rho` sets the structured law's AR(1) coefficients per (pos, rot, grip)
    (None: the paper's). Registered by name in `structrl.exploration.METHODS`."""

    chain: type[ExplorationScheme]
    law: str
    rho: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ValueError(f"a method's noise law is one of {LAWS}, got {self.law!r}")
        if self.rho is not None and self.law != "structured":
            raise ValueError("rho is a parameter of the structured law")

    @property
    def action_space(self) -> bool:
        return self.chain.action_space

    def build(self, model: FlowModel, *, denoise_steps: int, sigma: float, **overrides) -> ExplorationScheme:
        """The scheme for `model`; `overrides` set fields of the chain's config."""
        return self.chain.for_method(model, self, denoise_steps=denoise_steps, sigma=sigma, **overrides)
