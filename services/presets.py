"""Named presets for `structrl train`: the base noise level of its methods, and tasks.

The methods themselves are the exploration registry's (`structrl.exploration.METHODS`); the
default noise level is `structrl.exploration.default_sigma` of the policy's action statistics
(0.2 for z-scored actions, 0.05 in controller units), re-exported here with its two values.
"""

from __future__ import annotations

from dataclasses import dataclass

from structrl.agent import ExplorationSpec, saved_exploration
from structrl.checkpoint import Checkpoint
from structrl.data.normalize import NormStats
from structrl.exploration import (
    CONSISTENCY_VARIANTS,
    METHODS,
    SIGMA_CONTROLLER_UNITS,
    SIGMA_NORMALISED,
    action_space_methods,
    default_sigma,
)

DEFAULT_METHOD: str = ExplorationSpec.method  # "structrl": the method a command explores with when none is named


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


def checkpoint_exploration(ckpt: Checkpoint, name: str | None = None, sigma: float | None = None) -> ExplorationSpec:
    """The exploration a command runs `ckpt` with (`ckpt` as the policy of its task, so that the
    default noise level is read from that task's statistics). The exploration the checkpoint saved
    (a trained run's scales, for which its noise heads were trained) when `name` is None or that
    method and no `sigma` is given; else `method(name or DEFAULT_METHOD, sigma, stats=ckpt.stats)`."""
    saved = saved_exploration(ckpt)
    if saved is not None and sigma is None and name in (None, saved.method):
        return saved
    return method(name or DEFAULT_METHOD, sigma, stats=ckpt.stats)


__all__ = [
    "DEFAULT_METHOD",
    "SIGMA_CONTROLLER_UNITS",
    "SIGMA_NORMALISED",
    "TASKS",
    "TaskPreset",
    "checkpoint_exploration",
    "default_sigma",
    "method",
]
