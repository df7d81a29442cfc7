"""The action-space chain: StructRL (structured noise) and the Gaussian Baseline.

The decoder runs as a deterministic ODE (`flow.euler_integrate`) to the clean chunk and the noise
law adds Delta at the output, a = x0_clean + Delta. The rollout stores a late state x_{t_n};
`evaluate` replays only the last n steps from it with gradients (last-step replay, paper
Eq. 7-9), forms Delta_theta = a - x0_hat and evaluates the noise density (Eq. 6 / 14).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from structrl.exploration.base import Evaluated, ExplorationScheme, Method, Sampled, full_index, per_group
from structrl.flow import euler_integrate, euler_step, flow_times, sample_noise
from structrl.models.base import FlowModel
from structrl.noise import SIGMA_NORMALISED, GaussianNoise, NoiseLaw, StructuredNoiseConfig, StructuredNoiseHead
from structrl.rng import Generator, randint

REPLAY_MODES = ("euler", "jump")


def jump_to_zero(model: FlowModel, x: torch.Tensor, t: float, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One Euler jump from time t straight to 0: x0 = x_t - t v(x_t, t). Returns (x0, h)."""
    x0, _, h = euler_step(model, x, t, t, ctx)
    return x0, h


@dataclass(frozen=True)
class ActionSpaceConfig:
    """An action-space scheme and its train-inference consistency setting.

    replay_depth n: the stored state is x_{t_n}, n steps before the end (n = 1: last-step replay).
    train_replay: "euler" replays the last n Euler steps (consistent with the rollout for any n);
        "jump" replays one jump x_{t_n} -> 0 of size t_n.
    inference: "euler" runs all T steps at rollout; "jump" runs T - n steps then the same jump.
    random_depth: draw n uniformly in [1, T] per rollout call (the "Random" replay of ablation c).
    Named presets: `consistency_variant`.
    """

    noise: str = "structured"  # the noise law: "structured" (StructRL) or "gaussian" (the Baseline)
    denoise_steps: int = 4
    replay_depth: int = 1
    train_replay: str = "euler"
    inference: str = "euler"
    random_depth: bool = False
    gaussian_sigma: float = SIGMA_NORMALISED  # z-scored actions' default (`structrl.noise.SIGMA_NORMALISED`)
    learn_gaussian_sigma: bool = False
    structured: StructuredNoiseConfig = field(default_factory=StructuredNoiseConfig)

    def __post_init__(self) -> None:
        if self.noise not in ("structured", "gaussian"):
            raise ValueError(f"noise must be 'structured' or 'gaussian', got {self.noise!r}")
        if self.denoise_steps < 1:
            raise ValueError(f"denoise_steps must be >= 1, got {self.denoise_steps}")
        if not 1 <= self.replay_depth <= self.denoise_steps:
            raise ValueError(
                f"replay_depth must be in [1, denoise_steps={self.denoise_steps}], got {self.replay_depth}"
            )
        if self.train_replay not in REPLAY_MODES or self.inference not in REPLAY_MODES:
            raise ValueError(f"train_replay and inference must be one of {REPLAY_MODES}")
        if not self.gaussian_sigma > 0:
            raise ValueError(f"gaussian_sigma must be > 0, got {self.gaussian_sigma}")


CONSISTENCY_VARIANTS = {
    # paper ablation (c): <training replay>-<inference>
    "last_last": dict(replay_depth=1, train_replay="euler", inference="euler"),
    "2ndlast_2ndlast": dict(replay_depth=2, train_replay="jump", inference="jump"),
    "2ndlast_last": dict(replay_depth=2, train_replay="jump", inference="euler"),
    "random_last": dict(replay_depth=1, train_replay="jump", inference="euler", random_depth=True),
}


def consistency_variant(name: str, **overrides) -> ActionSpaceConfig:
    if name not in CONSISTENCY_VARIANTS:
        raise ValueError(f"unknown consistency variant {name!r}; known: {sorted(CONSISTENCY_VARIANTS)}")
    return ActionSpaceConfig(**{**CONSISTENCY_VARIANTS[name], **overrides})


class ActionSpaceScheme(ExplorationScheme):
    """The deterministic ODE plus output noise from a structured or Gaussian law, trained by
    last-step replay."""

    action_space = True

    def __init__(self, model: FlowModel, config: ActionSpaceConfig) -> None:
        super().__init__()
        self.config = config
        self.denoise_steps = config.denoise_steps
        if config.noise == "structured":
            self.noise = StructuredNoiseHead(model.hidden_dim, model.action_groups, config.structured)
        else:
            self.noise = GaussianNoise(model.action_dim, config.gaussian_sigma, learnable=config.learn_gaussian_sigma)

    @classmethod
    def for_method(cls, model, method: Method, *, denoise_steps: int, sigma: float, **overrides) -> ActionSpaceScheme:
        """sigma is the structured law's sigma_base, or the Gaussian law's fixed std."""
        if method.law == "structured":
            structured = StructuredNoiseConfig(sigma_base=sigma, rho=method.rho or StructuredNoiseConfig.rho)
            law = {"noise": "structured", "structured": structured}
        else:
            law = {"noise": "gaussian", "gaussian_sigma": sigma}
        return cls(model, ActionSpaceConfig(denoise_steps=denoise_steps, **law, **overrides))

    def law(self, h: torch.Tensor) -> NoiseLaw:
        """The noise law at the decoder's hidden h [B, C, d_h] from the last step."""
        return self.noise.law(h)

    def row_separable(self, *, explore: bool) -> bool:
        return not self.config.random_depth  # a random depth is one draw for the whole batch

    def _depth(self, generator: Generator) -> int:
        if self.config.random_depth:
            return randint(1, self.denoise_steps + 1, generator)
        return self.config.replay_depth

    def sample(self, model, ctx, generator=None, *, explore=True) -> Sampled:
        steps = self.denoise_steps
        b = ctx.shape[0]
        x1 = sample_noise(b, model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
        n = self._depth(generator)
        jump = self.config.inference == "jump" and n > 1
        last = steps - n if jump else steps  # Euler steps before the jump (all of them without one)
        states, clean, h = [x1], x1, None
        if last > 0:
            trace = euler_integrate(model, ctx, x1, steps, stop_step=last)
            states, clean, h = trace.states, trace.states[-1], trace.hidden
        if jump:
            clean, h = jump_to_zero(model, clean, flow_times(steps)[last], ctx)
        law = self.law(h)
        delta = law.draw(generator) if explore else torch.zeros_like(clean)
        chain = torch.stack(states, dim=1) if self.config.random_depth else None
        return Sampled(
            action=clean + delta,
            clean=clean,
            latent=states[steps - n],
            latent_index=full_index(b, steps - n, ctx.device),
            log_prob=law.log_prob(delta),
            sigma=law.sigma,
            chain=chain,
        )

    def replay(self, model, ctx, latent, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """x0_hat and the decoder hidden from the stored x_{t_n} (gradients through n steps)."""
        steps = self.denoise_steps
        if self.config.train_replay == "jump":
            return jump_to_zero(model, latent, flow_times(steps)[steps - n], ctx)
        trace = euler_integrate(model, ctx, latent, steps, start_step=steps - n)
        return trace.x0, trace.hidden

    def evaluate(self, model, ctx, sampled: Sampled) -> Evaluated:
        stored = sampled.latent.detach()  # a constant of the replay: no gradient to x_{t_n}

        def replay(n: int, rows: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
            if rows is None:
                return self.replay(model, ctx, stored, n)
            return self.replay(model, ctx[rows], stored[rows], n)

        # one group per replay depth (one for a fixed n)
        x0_hat, hidden = per_group(self.denoise_steps - sampled.latent_index, replay)
        law = self.law(hidden)
        delta = sampled.action.detach() - x0_hat
        entropy = law.entropy()  # first: this order of the two graphs fixes the bits of their summed gradient
        return Evaluated(log_prob=law.log_prob(delta), sigma=law.sigma, rho=law.rho, entropy=entropy)
