"""The one act path of a flow policy: normalise the observation, encode it, sample, unnormalise.

`act` is used by `Agent.act` (rollouts and evaluation), `FlowPolicy.act` (the deterministic
policy of an SFT checkpoint) and the inference server's engine (one call per batch of requests).
What samples the chunk is an exploration scheme, or `EulerODE` for the noise-free policy: both
draw x1 first from the generator, so an `EulerODE` chunk equals any scheme's chunk with
explore=False from the same generator.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
import torch

from structrl.data.normalize import NormStats, pad_state
from structrl.exploration import Sampled
from structrl.flow import euler_sample
from structrl.models.base import FlowModel, Observation
from structrl.rng import Generator


class Sampler(Protocol):
    """What `act` samples with: an `ExplorationScheme`, or `EulerODE`."""

    def sample(
        self, model: FlowModel, ctx: torch.Tensor, generator: Generator = None, *, explore: bool = True
    ) -> Sampled: ...


@dataclass(frozen=True)
class EulerODE:
    """The noise-free policy: the Euler ODE from x1 ~ N(0, I) to the clean chunk
    (`flow.euler_sample`). Its record stores x1 as the latent; nothing in it is random but x1."""

    denoise_steps: int

    def sample(self, model: FlowModel, ctx: torch.Tensor, generator: Generator = None, *, explore: bool = False):
        if explore:
            raise ValueError("the Euler ODE draws no noise to explore with; use an exploration scheme")
        trace = euler_sample(model, ctx, self.denoise_steps, generator=generator)
        x0, b = trace.x0, ctx.shape[0]
        return Sampled(action=x0, clean=x0, latent=trace.states[0],
                       latent_index=torch.zeros(b, dtype=torch.long, device=ctx.device),
                       log_prob=torch.zeros(b, device=ctx.device), sigma=torch.zeros_like(x0))  # fmt: skip


def model_input(
    stats: NormStats, obs: dict, device: torch.device | str, *, state_dim: int | None = None
) -> Observation:
    """A numpy observation batch as model input: "state" [N, S] (normalised here), and optionally
    "rgb" [N, H, W, 3] uint8 (the small decoder's one image), "images" {camera: [N, H, W, 3]
    uint8} (a VLA's cameras) and "prompt" (one string for the batch, or [N] strings), the keys
    `ChunkedEnv` observes in rgb mode. Images pass through unresized: the model family's one
    preprocessing function (`structrl.models.vla.preprocess_images`) resizes them.

    `state_dim` is the model's (`FlowModel.state_dim`): a wider one (a model trained on several
    tasks, at its widest task's width) gets the normalised state zero-padded, as SFT padded it."""
    normalised = model_state(stats, obs["state"], state_dim=state_dim)
    rgb, images = obs.get("rgb"), obs.get("images")
    if images is not None:
        images = {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in images.items()}
    return Observation(
        state=torch.from_numpy(normalised).to(device),
        rgb=None if rgb is None else torch.from_numpy(rgb).to(device),
        images=images,
        prompt=_prompt(obs.get("prompt")),
    )


def model_state(stats: NormStats, state: np.ndarray, *, state_dim: int | None = None) -> np.ndarray:
    """The state [..., S] as the model reads it: normalised, and zero-padded to a wider model's
    `state_dim` (see `model_input`). What rollout segments store as `obs`."""
    if state.shape[-1] != stats.obs_dim:
        raise ValueError(f"obs.state has {state.shape[-1]} dims, the policy expects {stats.obs_dim}")
    normalised = stats.normalize_obs(state)
    if state_dim is not None and state_dim > stats.obs_dim:
        normalised = pad_state(normalised, state_dim)
    return normalised


def _prompt(prompt) -> str | list[str] | None:
    """One string, or a list of one string per row (from a list or an [N] string array)."""
    if prompt is None or isinstance(prompt, str):
        return prompt
    if isinstance(prompt, np.ndarray):
        if prompt.ndim == 0:
            return str(prompt)
        if prompt.ndim != 1 or prompt.dtype.kind not in "UO":
            raise ValueError(f"obs.prompt must be a string or [N] strings, got an array {prompt.dtype} {prompt.shape}")
    bad = [type(p).__name__ for p in prompt if not isinstance(p, str)]
    if bad:
        raise ValueError(f"obs.prompt must hold strings, got {bad[0]}")
    return [str(p) for p in prompt]  # numpy's str_ as str


@dataclass
class Acted:
    """Chunks for a batch of observations: the sampler's record in the policy's action space and
    the executed and noise-free chunks in env units."""

    sampled: Sampled  # [N, ...] tensors on the model's device
    stats: NormStats

    @cached_property
    def action(self) -> np.ndarray:
        """[N, C, D] executed chunk in env units (unclipped)."""
        return self.stats.unnormalize_action(self.sampled.action.cpu().numpy())

    @cached_property
    def clean(self) -> np.ndarray:
        """[N, C, D] the noise-free chunk in env units."""
        return self.stats.unnormalize_action(self.sampled.clean.cpu().numpy())


def act(
    model: FlowModel,
    stats: NormStats,
    sampler: Sampler,
    obs: dict,
    *,
    generator: Generator = None,
    explore: bool = True,
    device: torch.device | str = "cpu",
) -> Acted:
    """encode -> sample -> unnormalise for a numpy observation batch (`model_input`'s keys; the
    caller sets grad mode)."""
    ctx = model.encode(model_input(stats, obs, device, state_dim=model.state_dim))
    return Acted(sampler.sample(model, ctx, generator, explore=explore), stats)
