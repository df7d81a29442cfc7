"""Exploration schemes: how a flow policy samples an executed chunk and scores it for RL.

Contract (DESIGN.md): `sample(model, ctx, generator) -> Sampled` and
`log_prob(model, ctx, sampled) -> [B]` (`evaluate` also returns sigma, rho, entropy).

Action-space schemes (the Gaussian baseline and StructRL) run the decoder as a deterministic ODE
to the clean chunk and add noise at the output, a = x0_clean + Delta. They store a late state
x_{t_n}; `log_prob` replays only the last n steps from it with gradients (last-step replay,
paper Eq. 7-9), forms Delta_theta = a - x0_hat and evaluates the noise density (Eq. 6 / 14).

In-chain schemes (the pi_RL baselines) inject noise inside the denoising chain: Flow-SDE makes
one step stochastic (RLinf's formulas), Flow-Noise makes every step stochastic with a learned
std, and Flow-SDE-structured injects StructRL's AR(1)/group noise at the stochastic step.

All chunks here live in the policy's normalised action space.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field

import torch
from torch import nn

from structrl.flow import euler_step, flow_times, sample_noise
from structrl.models.base import FlowModel
from structrl.noise import (
    GaussianNoise,
    StructuredNoiseConfig,
    StructuredNoiseHead,
    ar1_sample,
    gaussian_log_prob,
    structured_entropy,
    structured_log_prob,
)
from structrl.rng import Generator, randint, randn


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
    version: int = 0

    def index(self, idx: torch.Tensor) -> Sampled:
        pick = lambda x: None if x is None else x[idx]  # noqa: E731
        return Sampled(
            action=self.action[idx], clean=self.clean[idx], latent=self.latent[idx],
            latent_index=self.latent_index[idx], log_prob=self.log_prob[idx], sigma=self.sigma[idx],
            target=pick(self.target), chain=pick(self.chain), version=self.version,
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
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


class ExplorationScheme(nn.Module, abc.ABC):
    """A policy's exploration: its learnable noise parameters live in this module."""

    name: str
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


def _full_like_index(batch: int, value: int, device) -> torch.Tensor:
    return torch.full((batch,), value, dtype=torch.long, device=device)


def jump_to_zero(model: FlowModel, x: torch.Tensor, t: float, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One Euler jump from time t straight to 0: x0 = x_t - t v(x_t, t). Returns (x0, h)."""
    x0, _, h = euler_step(model, x, t, t, ctx)
    return x0, h


# ---------------------------------------------------------------------------- action space
REPLAY_MODES = ("euler", "jump")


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

    noise: str = "structured"  # "structured" (StructRL) or "gaussian" (the Baseline)
    denoise_steps: int = 4
    replay_depth: int = 1
    train_replay: str = "euler"
    inference: str = "euler"
    random_depth: bool = False
    gaussian_sigma: float = 0.2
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
    """StructRL (structured noise) or the Gaussian Baseline, trained by last-step replay."""

    def __init__(self, model: FlowModel, config: ActionSpaceConfig) -> None:
        super().__init__()
        self.config = config
        self.name = "structrl" if config.noise == "structured" else "gaussian"
        self.denoise_steps = config.denoise_steps
        if config.noise == "structured":
            self.noise = StructuredNoiseHead(model.hidden_dim, model.action_groups, config.structured)
        else:
            self.noise = GaussianNoise(model.action_dim, config.gaussian_sigma, learnable=config.learn_gaussian_sigma)

    def noise_params(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        if isinstance(self.noise, StructuredNoiseHead):
            return self.noise(h)
        return self.noise(h), None

    def _log_prob(self, delta, sigma, rho) -> torch.Tensor:
        return gaussian_log_prob(delta, sigma) if rho is None else structured_log_prob(delta, sigma, rho)

    def row_separable(self, *, explore: bool) -> bool:
        return not self.config.random_depth  # a random depth is one draw for the whole batch

    def _depth(self, generator: Generator) -> int:
        if self.config.random_depth:
            return randint(1, self.denoise_steps + 1, generator)
        return self.config.replay_depth

    def sample(self, model, ctx, generator=None, *, explore=True) -> Sampled:
        steps = self.denoise_steps
        times = flow_times(steps)
        b = ctx.shape[0]
        x = sample_noise(b, model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
        n = self._depth(generator)
        states = [x]
        jump = self.config.inference == "jump" and n > 1
        last = steps - n if jump else steps
        h = None
        for k in range(last):
            x, _, h = euler_step(model, x, times[k], 1.0 / steps, ctx)
            states.append(x)
        if jump:
            x, h = jump_to_zero(model, x, times[last], ctx)
        clean = x
        sigma, rho = self.noise_params(h)
        if explore:
            delta = (
                ar1_sample(sigma, rho, generator)
                if rho is not None
                else sigma * randn(sigma.shape, generator, dtype=sigma.dtype, device=sigma.device)
            )
        else:
            delta = torch.zeros_like(clean)
        chain = torch.stack(states, dim=1) if self.config.random_depth else None
        return Sampled(
            action=clean + delta,
            clean=clean,
            latent=states[steps - n],
            latent_index=_full_like_index(b, steps - n, ctx.device),
            log_prob=self._log_prob(delta, sigma, rho),
            sigma=sigma,
            chain=chain,
        )

    def replay(self, model, ctx, latent, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """x0_hat and the decoder hidden from the stored x_{t_n} (gradients through n steps)."""
        steps = self.denoise_steps
        times = flow_times(steps)
        if self.config.train_replay == "jump":
            return jump_to_zero(model, latent, times[steps - n], ctx)
        x, h = latent, None
        for k in range(steps - n, steps):
            x, _, h = euler_step(model, x, times[k], 1.0 / steps, ctx)
        return x, h

    def evaluate(self, model, ctx, sampled: Sampled) -> Evaluated:
        steps = self.denoise_steps
        depths = steps - sampled.latent_index
        stored = sampled.latent.detach()  # a constant of the replay: no gradient to x_{t_n}
        x0_hat = torch.empty_like(sampled.action)
        hidden = None
        for n in torch.unique(depths).tolist():  # one group per replay depth (one for fixed n)
            idx = (depths == n).nonzero(as_tuple=True)[0]
            whole = len(idx) == len(depths)
            latent = stored if whole else stored[idx]
            x, h = self.replay(model, ctx if whole else ctx[idx], latent, int(n))
            if whole:
                x0_hat, hidden = x, h
                break
            x0_hat = x0_hat.index_put((idx,), x)
            if hidden is None:
                hidden = h.new_empty(len(depths), *h.shape[1:])
            hidden = hidden.index_put((idx,), h)
        sigma, rho = self.noise_params(hidden)
        delta = sampled.action.detach() - x0_hat
        entropy = (
            structured_entropy(sigma, rho)
            if rho is not None
            else (0.5 * (math.log(2 * math.pi) + 1) + torch.log(sigma)).sum(dim=(1, 2))
        )
        return Evaluated(log_prob=self._log_prob(delta, sigma, rho), sigma=sigma, rho=rho, entropy=entropy,
                         extras={"x0_hat": x0_hat})  # fmt: skip


# ---------------------------------------------------------------------------- in-chain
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

    def __init__(self, model: FlowModel, config: FlowSDEConfig) -> None:
        super().__init__()
        self.config = config
        self.denoise_steps = config.denoise_steps
        self.name = "flow_sde_structured" if config.structured is not None else "flow_sde"
        self.noise = (
            StructuredNoiseHead(model.hidden_dim, model.action_groups, config.structured)
            if config.structured is not None
            else None
        )

    def _transition(self, model, x, k: int, ctx):
        """(mean, sigma [B,C,D], rho or None) of the stochastic transition from step k."""
        times = flow_times(self.denoise_steps)
        t, t_next = times[k], times[k + 1]
        v, h = model.velocity(x, torch.tensor(t, dtype=x.dtype, device=x.device), ctx)
        mean, std = flow_sde_moments(x, v, t, t - t_next, t_next, self.config.noise_level)
        if self.noise is None:
            return mean, torch.full_like(mean, std), None
        mult = self.noise.multiplier(h)  # group-aware multipliers, sigma_base unused in-chain
        return mean, std * mult, self.noise.rho()

    def row_separable(self, *, explore: bool) -> bool:
        return not explore  # the stochastic step is one draw for the whole batch

    def _score(self, diff, sigma, rho):
        return gaussian_log_prob(diff, sigma) if rho is None else structured_log_prob(diff, sigma, rho)

    def sample(self, model, ctx, generator=None, *, explore=True) -> Sampled:
        steps = self.denoise_steps
        times = flow_times(steps)
        b = ctx.shape[0]
        # x1 first: with explore=False every scheme then decodes the same x1 from one generator
        x = sample_noise(b, model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
        hi = steps - 1 if self.config.never_last else steps
        # deterministic decoding draws nothing else, so its generator stays in step with the others'
        k_star = randint(0, hi, generator) if explore else 0
        latent = target = sigma = None
        log_prob = torch.zeros(b, device=ctx.device)
        for k in range(steps):
            if explore and k == k_star:
                latent = x
                mean, sigma, rho = self._transition(model, x, k, ctx)
                if rho is None:
                    diff = sigma * randn(sigma.shape, generator, dtype=x.dtype, device=x.device)
                else:
                    diff = ar1_sample(sigma, rho, generator)
                x = target = mean + diff
                log_prob = self._score(diff, sigma, rho)
            else:
                x, _, _ = euler_step(model, x, times[k], 1.0 / steps, ctx)
        if latent is None:  # deterministic: nothing to score
            latent, target, sigma = x, x, torch.zeros_like(x)
        return Sampled(action=x, clean=x, latent=latent, latent_index=_full_like_index(b, k_star, ctx.device),
                       log_prob=log_prob, sigma=sigma, target=target)  # fmt: skip

    def evaluate(self, model, ctx, sampled: Sampled) -> Evaluated:
        if sampled.target is None:
            raise ValueError("Flow-SDE samples must carry the sampled next state (target)")
        log_prob = torch.empty(sampled.action.shape[0], device=sampled.action.device)
        sigma_out = torch.empty_like(sampled.action)
        rho_out = None
        for k in torch.unique(sampled.latent_index).tolist():
            idx = (sampled.latent_index == k).nonzero(as_tuple=True)[0]
            mean, sigma, rho = self._transition(model, sampled.latent[idx].detach(), int(k), ctx[idx])
            lp = self._score(sampled.target[idx] - mean, sigma, rho)
            log_prob = log_prob.index_put((idx,), lp)
            sigma_out = sigma_out.index_put((idx,), sigma)
            rho_out = rho
        return Evaluated(log_prob=log_prob, sigma=sigma_out, rho=rho_out)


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
    """Every step stochastic with a learned, tanh-bounded log-variance; the joint log-prob of the
    whole chain includes the N(0, I) density of x1."""

    name = "flow_noise"

    def __init__(self, model: FlowModel, config: FlowNoiseConfig) -> None:
        super().__init__()
        self.config = config
        self.denoise_steps = config.denoise_steps
        self.head = nn.Sequential(
            nn.Linear(model.hidden_dim, config.head_hidden), nn.SiLU(), nn.Linear(config.head_hidden, model.action_dim)
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def std(self, h: torch.Tensor) -> torch.Tensor:
        lo, hi = 2 * math.log(self.config.std_min), 2 * math.log(self.config.std_max)
        logvar = lo + (hi - lo) * 0.5 * (torch.tanh(self.head(h)) + 1)
        return torch.exp(0.5 * logvar)

    def _step(self, model, x, k, ctx):
        times = flow_times(self.denoise_steps)
        mean, _, h = euler_step(model, x, times[k], 1.0 / self.denoise_steps, ctx)
        return mean, self.std(h)

    def sample(self, model, ctx, generator=None, *, explore=True) -> Sampled:
        steps = self.denoise_steps
        b = ctx.shape[0]
        x = sample_noise(b, model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
        chain = [x]
        log_prob = gaussian_log_prob(x, 1.0)
        sigma = torch.zeros_like(x)
        for k in range(steps):
            mean, std = self._step(model, x, k, ctx)
            if explore:
                diff = std * randn(std.shape, generator, dtype=x.dtype, device=x.device)
                log_prob = log_prob + gaussian_log_prob(diff, std)
                x = mean + diff
                sigma = std
            else:
                x = mean
            chain.append(x)
        return Sampled(action=x, clean=x, latent=chain[0], latent_index=_full_like_index(b, 0, ctx.device),
                       log_prob=log_prob, sigma=sigma, chain=torch.stack(chain, dim=1))  # fmt: skip

    def evaluate(self, model, ctx, sampled: Sampled) -> Evaluated:
        if sampled.chain is None:
            raise ValueError("Flow-Noise samples must carry the whole chain")
        chain = sampled.chain.detach()
        log_prob = gaussian_log_prob(chain[:, 0], 1.0)
        std = None
        for k in range(self.denoise_steps):
            mean, std = self._step(model, chain[:, k], k, ctx)
            log_prob = log_prob + gaussian_log_prob(chain[:, k + 1] - mean, std)
        return Evaluated(log_prob=log_prob, sigma=std)


# ---------------------------------------------------------------------------- factory
SCHEMES = ("structrl", "gaussian", "flow_sde", "flow_noise", "flow_sde_structured", "structrl_rho_low")


def make_scheme(
    name: str, model: FlowModel, *, denoise_steps: int, sigma: float = 0.2, **overrides
) -> ExplorationScheme:
    """A scheme by method name (the presets of the paper's comparisons)."""
    if name in ("structrl", "structrl_rho_low"):
        rho = (0.2, 0.2, 0.2) if name == "structrl_rho_low" else StructuredNoiseConfig.rho
        structured = StructuredNoiseConfig(sigma_base=sigma, rho=rho)
        config = ActionSpaceConfig(noise="structured", denoise_steps=denoise_steps, structured=structured, **overrides)
        return ActionSpaceScheme(model, config)
    if name == "gaussian":
        config = ActionSpaceConfig(noise="gaussian", denoise_steps=denoise_steps, gaussian_sigma=sigma, **overrides)
        return ActionSpaceScheme(model, config)
    if name in ("flow_sde", "flow_sde_structured"):
        structured = StructuredNoiseConfig() if name == "flow_sde_structured" else None
        return FlowSDEScheme(model, FlowSDEConfig(denoise_steps=denoise_steps, structured=structured, **overrides))
    if name == "flow_noise":
        return FlowNoiseScheme(model, FlowNoiseConfig(denoise_steps=denoise_steps, **overrides))
    raise ValueError(f"unknown exploration scheme {name!r}; known: {SCHEMES}")
