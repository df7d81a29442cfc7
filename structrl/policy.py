"""A flow model used as a policy: normalise the observation, integrate the ODE, unnormalise.

`FlowPolicy.act` is the deterministic policy (clean chunk from a seeded x1). Exploration schemes
wrap the same pieces and add action-space or in-chain noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from structrl.checkpoint import Checkpoint, PolicyConfig, load_checkpoint
from structrl.data.normalize import NormStats
from structrl.flow import euler_sample
from structrl.models.base import FlowModel, Observation


@dataclass
class FlowPolicy:
    model: FlowModel
    stats: NormStats
    config: PolicyConfig
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @classmethod
    def from_checkpoint(cls, path_or_ckpt, *, device: str | torch.device = "cpu") -> FlowPolicy:
        ckpt = path_or_ckpt if isinstance(path_or_ckpt, Checkpoint) else load_checkpoint(path_or_ckpt)
        model = ckpt.build_model().to(device).eval()
        return cls(model=model, stats=ckpt.stats, config=ckpt.policy, device=torch.device(device))

    def observation(self, obs: dict[str, np.ndarray]) -> Observation:
        """Numpy env observation ([N, S] state, optional [N, H, W, 3] rgb) -> model input."""
        state = obs["state"]
        if state.shape[-1] != self.stats.obs_dim:
            raise ValueError(f"obs.state has {state.shape[-1]} dims, the policy expects {self.stats.obs_dim}")
        st = torch.from_numpy(self.stats.normalize_obs(state)).to(self.device)
        rgb = torch.from_numpy(obs["rgb"]).to(self.device) if "rgb" in obs else None
        return Observation(state=st, rgb=rgb)

    @torch.inference_mode()
    def act(self, obs: dict[str, np.ndarray], *, generator: torch.Generator | None = None) -> np.ndarray:
        """Clean action chunk [N, C, D] in the env's action units."""
        ctx = self.model.encode(self.observation(obs))
        trace = euler_sample(self.model, ctx, self.config.denoise_steps, generator=generator)
        return self.stats.unnormalize_action(trace.x0.cpu().numpy())
