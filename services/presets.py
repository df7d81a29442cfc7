"""Named presets for `structrl train`: the base noise level of its methods, and tasks.

The methods themselves are the exploration registry's (`structrl.exploration.METHODS`).
"""

from __future__ import annotations

from dataclasses import dataclass

from structrl.agent import ExplorationSpec
from structrl.data.normalize import NormStats
from structrl.exploration import CONSISTENCY_VARIANTS, METHODS, action_space_methods

# The base noise level when none is given. It is in the policy's action space, so it depends on how
# the checkpoint normalises actions (the in-chain methods ignore it and use their own scales):
# - z-scored actions (`structrl sft`'s default): units of each dimension's demo spread, as in the
#   paper's normalised VLA action spaces; 0.2 is the paper's ManiSkill setting;
# - controller units (`--action-norm none`): 0.05, about the demos' own per-dimension spread in
#   position and 1-8x it in rotation on PushCube (docs/RESULTS.md, "Noise in the demos' units").
SIGMA_NORMALISED = 0.2
SIGMA_CONTROLLER_UNITS = 0.05


def default_sigma(stats: NormStats | None) -> float:
    """The base noise level for a policy whose action statistics are `stats` (None: controller units)."""
    return SIGMA_NORMALISED if stats is not None and stats.actions_normalised else SIGMA_CONTROLLER_UNITS


@dataclass(frozen=True)
class TaskPreset:
    max_episode_steps: int
    # ManiSkill's normalised dense reward: on two CPU cores a sparse success signal is too rare
    # for a learning curve within ~1e5 env steps; success is still what evaluation reports
    reward_mode: str = "normalized_dense"
    segment_chunks: int = 32


TASKS: dict[str, TaskPreset] = {
    "PushCube-v1": TaskPreset(max_episode_steps=100),
    "PickCube-v1": TaskPreset(max_episode_steps=150),
    "StackCube-v1": TaskPreset(max_episode_steps=250),
    "PegInsertionSide-v1": TaskPreset(max_episode_steps=300),
    "PlugCharger-v1": TaskPreset(max_episode_steps=300, reward_mode="sparse"),  # no dense reward
}


def method(
    name: str,
    sigma: float | None = None,
    *,
    stats: NormStats | None = None,
    consistency: str | None = None,
    denoise_steps: int | None = None,
) -> ExplorationSpec:
    """The exploration of registered method `name` (a ValueError naming the known ones if none),
    at base noise level `sigma` (None: `default_sigma(stats)`, the policy's action statistics).
    `consistency` picks a train-inference consistency variant of an action-space method (the
    paper's ablation c: last_last, 2ndlast_2ndlast, 2ndlast_last, random_last); `denoise_steps`
    replaces the checkpoint's T for the run (ablation d)."""
    METHODS[name]  # raises for an unknown name
    overrides: tuple = ()
    if consistency is not None:
        if consistency not in CONSISTENCY_VARIANTS:
            raise ValueError(f"unknown consistency variant {consistency!r}; known: {sorted(CONSISTENCY_VARIANTS)}")
        if name not in action_space_methods():
            raise ValueError(
                f"consistency variants are for action-space methods {action_space_methods()}, not {name!r}"
            )
        overrides = tuple(CONSISTENCY_VARIANTS[consistency].items())
    return ExplorationSpec(name, default_sigma(stats) if sigma is None else sigma, overrides, denoise_steps)
