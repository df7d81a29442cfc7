"""Named presets for `structrl train`: methods (exploration schemes) and tasks."""

from __future__ import annotations

from dataclasses import dataclass

from structrl.agent import ExplorationSpec

# The paper's comparisons (Sec. 5, ablation b). sigma is the base noise level in the policy's
# action space (controller units); the in-chain schemes ignore it and use their own scales.
METHODS: dict[str, ExplorationSpec] = {
    "structrl": ExplorationSpec("structrl", 0.05),
    "structrl_rho_low": ExplorationSpec("structrl_rho_low", 0.05),
    "gaussian": ExplorationSpec("gaussian", 0.05),
    "flow_sde": ExplorationSpec("flow_sde", 0.05),
    "flow_noise": ExplorationSpec("flow_noise", 0.05),
    "flow_sde_structured": ExplorationSpec("flow_sde_structured", 0.05),
}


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


def method(name: str, sigma: float | None = None) -> ExplorationSpec:
    if name not in METHODS:
        import difflib

        close = difflib.get_close_matches(name, METHODS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown method {name!r}{hint}; known: {sorted(METHODS)}")
    spec = METHODS[name]
    return spec if sigma is None else ExplorationSpec(spec.scheme, sigma, spec.overrides)
