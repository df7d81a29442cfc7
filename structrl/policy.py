"""A flow model used as a deterministic policy: normalise the observation, integrate the ODE from
a seeded x1, unnormalise (`structrl.acting.act` with `EulerODE`).

`FlowPolicy.act` gives the clean chunk an exploration scheme gives with explore=False from the
same generator; the agent (`structrl.agent`) adds the scheme's noise and a value head.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from structrl.acting import EulerODE, act, model_input
from structrl.checkpoint import Checkpoint, PolicyConfig, load_checkpoint
from structrl.data.normalize import NormStats
from structrl.models.base import FlowModel, Observation


def observed_fields(model: FlowModel, config: PolicyConfig) -> dict:
    """The `EnvSpec` fields of what a policy observes: a policy with named cameras (a VLA) observes
    them rendered at its image size (and the rgb mode's prompt), one trained on the rgb mode's
    state vector (`PolicyConfig.obs_mode`) observes the rgb mode; {} for a state policy."""
    cameras = tuple(getattr(model, "cameras", ()))
    observed: dict = {}
    if cameras or config.obs_mode == "rgb":
        observed["obs_mode"] = "rgb"
    if cameras:
        observed["cameras"] = cameras
    if model.image_size is not None:
        observed["image_size"] = model.image_size
    return observed


@dataclass
class FlowPolicy:
    model: FlowModel
    stats: NormStats
    config: PolicyConfig
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @classmethod
    def from_checkpoint(cls, path_or_ckpt, *, device: str | torch.device = "cpu") -> FlowPolicy:
        """From an SFT or an agent checkpoint (its model; the agent's extra tensors are not read)."""
        ckpt = path_or_ckpt if isinstance(path_or_ckpt, Checkpoint) else load_checkpoint(path_or_ckpt)
        model = ckpt.build_model().to(device).eval()
        return cls(model=model, stats=ckpt.stats, config=ckpt.policy, device=torch.device(device))

    def env_spec(self, **overrides):
        """The `EnvSpec` this policy acts in: its task and control mode, and what it observes
        (`observed_fields`). `overrides`: other EnvSpec fields."""
        from structrl.envs.maniskill import EnvSpec

        observed = observed_fields(self.model, self.config)
        return EnvSpec(task=self.config.task, control_mode=self.config.control_mode, **{**observed, **overrides})

    def observation(self, obs: dict) -> Observation:
        """Numpy observation batch (state; rgb or named images and a prompt: `acting.model_input`) ->
        model input."""
        return model_input(self.stats, obs, self.device, state_dim=self.model.state_dim)

    @torch.inference_mode()
    def act(self, obs: dict, *, generator: torch.Generator | None = None) -> np.ndarray:
        """Clean action chunk [N, C, D] in the env's action units."""
        ode = EulerODE(self.config.denoise_steps)
        return act(self.model, self.stats, ode, obs, generator=generator, explore=False, device=self.device).action
