"""Exploration: how a flow policy samples an executed chunk and scores it for RL.

The words, one per concept:
- a *method* is what a user names (`structrl train --method`, `ExplorationSpec.method`): one
  entry of the registry `METHODS`, a chain x a noise law (`Method`);
- a *chain* is how the denoising runs and where the noise enters: `ActionSpaceScheme` (the Euler
  ODE to the clean chunk and noise added at the output, trained by last-step replay),
  `FlowSDEScheme` (one stochastic step) and `FlowNoiseScheme` (every step stochastic); the ODE
  itself is `structrl.flow.euler_integrate`;
- a *noise law* is the density of one draw, `structrl.noise.GaussianLaw` | `StructuredLaw`
  (draw, log_prob, entropy);
- an *exploration scheme* (`ExplorationScheme`) is the module `make_scheme` builds from a method
  for one model; its noise parameters are trained with the policy.

Contract (DESIGN.md): `sample(model, ctx, generator) -> Sampled` and
`log_prob(model, ctx, sampled) -> [B]` (`evaluate` also returns sigma, rho, entropy). All chunks
here live in the policy's normalised action space.

A new method is one registry entry (a new chain is a new `ExplorationScheme` subclass):

    from structrl.exploration import ActionSpaceScheme, Method, register_method
    register_method("structrl_rho_high", Method(ActionSpaceScheme, "structured", rho=(0.95, 0.9, 0.9)))
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from structrl.exploration.action_space import (
    CONSISTENCY_VARIANTS,
    REPLAY_MODES,
    ActionSpaceConfig,
    ActionSpaceScheme,
    consistency_variant,
    jump_to_zero,
)
from structrl.exploration.base import LAWS, Evaluated, ExplorationScheme, Method, Sampled
from structrl.exploration.in_chain import (
    FlowNoiseConfig,
    FlowNoiseScheme,
    FlowSDEConfig,
    FlowSDEScheme,
    flow_sde_moments,
)
from structrl.models.base import FlowModel
from structrl.noise import SIGMA_CONTROLLER_UNITS, SIGMA_NORMALISED
from structrl.registry import Registry

if TYPE_CHECKING:
    from structrl.data.normalize import NormStats

# The paper's comparisons (Sec. 5, ablation b).
METHODS: Registry[Method] = Registry(
    "method",
    {
        "structrl": Method(ActionSpaceScheme, "structured"),
        "gaussian": Method(ActionSpaceScheme, "gaussian"),
        "flow_sde": Method(FlowSDEScheme, "gaussian"),
        "flow_noise": Method(FlowNoiseScheme, "gaussian"),
        "flow_sde_structured": Method(FlowSDEScheme, "structured"),
        "structrl_rho_low": Method(ActionSpaceScheme, "structured", rho=(0.2, 0.2, 0.2)),
    },
)


def register_method(name: str, method: Method) -> Method:
    """Add a method under `name` (e.g. from the module that defines its chain)."""
    return METHODS.register(name, method)


def method_names() -> tuple[str, ...]:
    return METHODS.names()


def action_space_methods() -> tuple[str, ...]:
    """Methods whose noise is added to the clean chunk (the ones AWAC can train: T = 1 from x1)."""
    return tuple(name for name, method in METHODS.items() if method.action_space)


def default_sigma(stats: NormStats | None) -> float:
    """The base noise level for a policy whose action statistics are `stats` (None: controller
    units), the one every command uses when given none. The level is in the policy's action space,
    so it depends on how the checkpoint normalises actions (the in-chain methods ignore it and use
    their own scales):
    - z-scored actions (`structrl sft`'s default): units of each dimension's demo spread, as in the
      paper's normalised VLA action spaces; SIGMA_NORMALISED = 0.2 is the paper's ManiSkill setting;
    - controller units (`--action-norm none`): SIGMA_CONTROLLER_UNITS = 0.05, about the demos' own
      per-dimension spread in position and 1-8x it in rotation on PushCube (docs/RESULTS.md, "Noise
      in the demos' units")."""
    return SIGMA_NORMALISED if stats is not None and stats.actions_normalised else SIGMA_CONTROLLER_UNITS


def make_scheme(
    name: str, model: FlowModel, *, denoise_steps: int, sigma: float = SIGMA_NORMALISED, **overrides
) -> ExplorationScheme:
    """The exploration scheme of method `name` for `model`; sigma is the base noise level of the
    methods that take one (default: z-scored actions'; a caller with the policy's statistics passes
    `default_sigma(stats)`), `overrides` set fields of the chain's config."""
    return METHODS[name].build(model, denoise_steps=denoise_steps, sigma=sigma, **overrides)


__all__ = [
    "CONSISTENCY_VARIANTS",
    "LAWS",
    "METHODS",
    "REPLAY_MODES",
    "SIGMA_CONTROLLER_UNITS",
    "SIGMA_NORMALISED",
    "ActionSpaceConfig",
    "ActionSpaceScheme",
    "Evaluated",
    "ExplorationScheme",
    "FlowNoiseConfig",
    "FlowNoiseScheme",
    "FlowSDEConfig",
    "FlowSDEScheme",
    "Method",
    "Sampled",
    "action_space_methods",
    "consistency_variant",
    "default_sigma",
    "flow_sde_moments",
    "jump_to_zero",
    "make_scheme",
    "method_names",
    "register_method",
]
