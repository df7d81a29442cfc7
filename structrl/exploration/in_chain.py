"""In-chain chains (the pi_RL baselines): noise injected inside the denoising chain.

Flow-SDE makes one step stochastic (RLinf's formulas) with a Gaussian law, or with StructRL's
AR(1)/group law (Flow-SDE-structured); Flow-Noise makes every step stochastic with a learned std.
Their log-probs are per-transition densities of those steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from structrl.exploration.base import Evaluated, ExplorationScheme, Method, Sampled, full_index, per_group
from structrl.flow import euler_integrate, euler_step, flow_times, sample_noise
from structrl.models.base import FlowModel
from structrl.noise import GaussianLaw, NoiseLaw, StructuredNoiseConfig, StructuredNoiseHead, gaussian_log_prob
from structrl.rng import randint


def flow_sde_moments(
    x_t: torch.Tensor, v: torch.Tensor, t: float, delta: float, t_next: float, noise_level: float
) -> tuple[torch.Tensor, float]:
    """Mean and std of Flow-SDE's transition from time t (RLinf's pi_RL formulas).

    x0_hat = x_t - v t, x1_hat = x_t + v (1 - t); sigma_t = a sqrt(t / (1 - t')) with t' = t,
    except at t = 1 where t' is the next time; mean = x0_hat (1 - (t - delta))
    + x1_hat (t - delta - sigma_t^2 delta / (2 t)); std = sqrt(delta) sigma_t.
    """
    t_den = t_next if t >= 1.0 else t
    sigma_t = noise_level * math.sqrt(t / (1.0 - t_den))
    x0_hat = x_t - v * t
    x1_hat = x_t + v * (1.0 - t)
    mean = x0_hat * (1.0 - (t - delta)) + x1_hat * (t - delta - sigma_t**2 * delta / (2.0 * t))
    return mean, math.sqrt(delta) * sigma_t


@dataclass(frozen=True)
class FlowSDEConfig:
    denoise_steps: int = 4
    noise_level: float = 0.5  # RLinf's default a
    never_last: bool = False  # never make the last step the stochastic one
    structured: StructuredNoiseConfig | None = None  # set: Flow-SDE-structured

    def __post_init__(self) -> None:
        if self.denoise_steps < 1 or (self.never_last and self.denoise_steps < 2):
            raise ValueError("denoise_steps must be >= 1 (>= 2 with never_last)")
        if not self.noise_level > 0:
            raise ValueError(f"noise_level must be > 0, got {self.noise_level}")


class FlowSDEScheme(ExplorationScheme):
    """One stochastic denoising step per rollout call (index shared by the batch), ODE elsewhere."""

    action_space = False

    def __init__(self, model: FlowModel, config: FlowSDEConfig) -> None:
        super().__init__()
        self.config = config
        self.denoise_steps = config.denoise_steps
        self.noise = (
            StructuredNoiseHead(model.hidden_dim, model.action_groups, config.structured)
            if config.structured is not None
            else None
        )

    @classmethod
    def for_method(cls, model, method: Method, *, denoise_steps: int, sigma: float, **overrides) -> FlowSDEScheme:
        """The step's std comes from the SDE (`noise_level`), so sigma is not read; the structured
        law multiplies it by the group-aware multipliers of its head."""
        structured = None
        if method.law == "structured":
            structured = StructuredNoiseConfig() if method.rho is None else StructuredNoiseConfig(rho=method.rho)
        return cls(model, FlowSDEConfig(denoise_steps=denoise_steps, structured=structured, **overrides))

    def _transition(self, model, x, k: int, ctx) -> tuple[torch.Tensor, NoiseLaw]:
        """(mean, noise law) of the stochastic transition from step k."""
        times = flow_times(self.denoise_steps)
        t, t_next = times[k], times[k + 1]
        v, h = model.velocity(x, torch.tensor(t, dtype=x.dtype, device=x.device), ctx)
        mean, std = flow_sde_moments(x, v, t, t - t_next, t_next, self.config.noise_level)
        if self.noise is None:
            return mean, GaussianLaw(torch.full_like(mean, std))
        return mean, self.noise.law(h, scale=std)  # sigma_base unused in-chain

    def row_separable(self, *, explore: bool) -> bool:
        return not explore  # the stochastic step is one draw for the whole batch

    def sample(self, model, ctx, generator=None, *, explore=True) -> Sampled:
        steps = self.denoise_steps
        b = ctx.shape[0]
        # x1 first: with explore=False every scheme then decodes the same x1 from one generator
        x = sample_noise(b, model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
        if not explore:  # deterministic decoding draws nothing else, so its generator stays in step
            x = euler_integrate(model, ctx, x, steps).x0
            return Sampled(action=x, clean=x, latent=x, latent_index=full_index(b, 0, ctx.device),
                           log_prob=torch.zeros(b, device=ctx.device), sigma=torch.zeros_like(x), target=x)  # fmt: skip
        k_star = randint(0, steps - 1 if self.config.never_last else steps, generator)
        if k_star > 0:
            x = euler_integrate(model, ctx, x, steps, stop_step=k_star).states[-1]
        latent = x
        mean, law = self._transition(model, x, k_star, ctx)
        diff = law.draw(generator)
        x = target = mean + diff
        if k_star + 1 < steps:
            x = euler_integrate(model, ctx, x, steps, start_step=k_star + 1).x0
        return Sampled(action=x, clean=x, latent=latent, latent_index=full_index(b, k_star, ctx.device),
                       log_prob=law.log_prob(diff), sigma=law.sigma, target=target)  # fmt: skip

    def evaluate(self, model, ctx, sampled: Sampled) -> Evaluated:
        if sampled.target is None:
            raise ValueError("Flow-SDE samples must carry the sampled next state (target)")
        latent, target = sampled.latent.detach(), sampled.target

        def score(k: int, rows: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
            pick = (lambda x: x) if rows is None else (lambda x: x[rows])
            mean, law = self._transition(model, pick(latent), k, pick(ctx))
            return law.log_prob(pick(target) - mean), law.sigma

        log_prob, sigma = per_group(sampled.latent_index, score)  # one group per stochastic step
        return Evaluated(log_prob=log_prob, sigma=sigma, rho=None if self.noise is None else self.noise.rho())


@dataclass(frozen=True)
class FlowNoiseConfig:
    denoise_steps: int = 4
    std_min: float = 0.08  # RLinf's bounds on the learned std
    std_max: float = 0.16
    head_hidden: int = 64

    def __post_init__(self) -> None:
        if not 0 < self.std_min < self.std_max:
            raise ValueError(f"need 0 < std_min < std_max, got {self.std_min}, {self.std_max}")


class FlowNoiseScheme(ExplorationScheme):
    """Every step stochastic with a learned, tanh-bounded log-variance (a Gaussian law per step);
    the joint log-prob of the whole chain includes the N(0, I) density of x1."""

    action_space = False

    def __init__(self, model: FlowModel, config: FlowNoiseConfig) -> None:
        super().__init__()
        self.config = config
        self.denoise_steps = config.denoise_steps
        self.head = nn.Sequential(
            nn.Linear(model.hidden_dim, config.head_hidden), nn.SiLU(), nn.Linear(config.head_hidden, model.action_dim)
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    @classmethod
    def for_method(cls, model, method: Method, *, denoise_steps: int, sigma: float, **overrides) -> FlowNoiseScheme:
        """The std is learned within the config's bounds, so sigma is not read."""
        if method.law != "gaussian":
            raise ValueError(f"Flow-Noise draws from a Gaussian law, not a {method.law} one")
        return cls(model, FlowNoiseConfig(denoise_steps=denoise_steps, **overrides))

    def std(self, h: torch.Tensor) -> torch.Tensor:
        lo, hi = 2 * math.log(self.config.std_min), 2 * math.log(self.config.std_max)
        logvar = lo + (hi - lo) * 0.5 * (torch.tanh(self.head(h)) + 1)
        return torch.exp(0.5 * logvar)

    def _step(self, model, x, k, ctx) -> tuple[torch.Tensor, GaussianLaw]:
        """(mean, noise law) of the stochastic step k from x."""
        mean, _, h = euler_step(model, x, flow_times(self.denoise_steps)[k], 1.0 / self.denoise_steps, ctx)
        return mean, GaussianLaw(self.std(h))

    def sample(self, model, ctx, generator=None, *, explore=True) -> Sampled:
        b = ctx.shape[0]
        x1 = sample_noise(b, model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
        log_prob = gaussian_log_prob(x1, 1.0)
        if not explore:
            trace = euler_integrate(model, ctx, x1, self.denoise_steps)
            return Sampled(action=trace.x0, clean=trace.x0, latent=x1, latent_index=full_index(b, 0, ctx.device),
                           log_prob=log_prob, sigma=torch.zeros_like(x1),
                           chain=torch.stack(trace.states, dim=1))  # fmt: skip
        x, chain = x1, [x1]
        for k in range(self.denoise_steps):  # every step draws: the chain is no longer the ODE
            mean, law = self._step(model, x, k, ctx)
            diff = law.draw(generator)
            log_prob = log_prob + law.log_prob(diff)
            x = mean + diff
            chain.append(x)
        return Sampled(action=x, clean=x, latent=x1, latent_index=full_index(b, 0, ctx.device),
                       log_prob=log_prob, sigma=law.sigma, chain=torch.stack(chain, dim=1))  # fmt: skip

    def evaluate(self, model, ctx, sampled: Sampled) -> Evaluated:
        if sampled.chain is None:
            raise ValueError("Flow-Noise samples must carry the whole chain")
        chain = sampled.chain.detach()
        log_prob = gaussian_log_prob(chain[:, 0], 1.0)
        law = None
        for k in range(self.denoise_steps):
            mean, law = self._step(model, chain[:, k], k, ctx)
            log_prob = log_prob + law.log_prob(chain[:, k + 1] - mean)
        assert law is not None
        return Evaluated(log_prob=log_prob, sigma=law.sigma)
