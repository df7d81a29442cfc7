"""An RL agent: a flow policy, its exploration scheme and a value head, shipped as one set of
tensors (to a weight store, a checkpoint, or a rollout worker).

Tensor names are prefixed: "model." (the flow decoder), "scheme." (noise parameters) and
"value." (the critic). Checkpoints written by the agent keep the decoder under the plain names
an SFT checkpoint uses, so `FlowPolicy.from_checkpoint` reads either.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from structrl.checkpoint import (
    EXTRA_PREFIXES,
    Checkpoint,
    PolicyConfig,
    load_checkpoint,
    load_weights_strict,
    save_checkpoint,
)
from structrl.data.normalize import NormStats
from structrl.exploration import ExplorationScheme, Sampled, make_scheme
from structrl.models.base import Observation
from structrl.models.state_flow import FlowModelConfig, TransformerFlow
from structrl.models.value import ValueHead


@dataclass(frozen=True)
class ExplorationSpec:
    """Which exploration scheme, at which base noise level, with which overrides (JSON-able)."""

    scheme: str = "structrl"
    sigma: float = 0.2
    overrides: tuple[tuple[str, object], ...] = ()

    def build(self, model, denoise_steps: int) -> ExplorationScheme:
        return make_scheme(self.scheme, model, denoise_steps=denoise_steps, sigma=self.sigma, **dict(self.overrides))

    def to_dict(self) -> dict:
        return {"scheme": self.scheme, "sigma": self.sigma, "overrides": [list(kv) for kv in self.overrides]}

    @classmethod
    def from_dict(cls, d: dict) -> ExplorationSpec:
        return cls(
            scheme=d["scheme"], sigma=float(d["sigma"]), overrides=tuple(tuple(kv) for kv in d.get("overrides", []))
        )


class Agent(nn.Module):
    def __init__(
        self, model: TransformerFlow, stats: NormStats, policy: PolicyConfig, exploration: ExplorationSpec
    ) -> None:
        super().__init__()
        self.model = model
        self.scheme = exploration.build(model, policy.denoise_steps)
        self.value = ValueHead(model.context_dim)
        self.stats = stats
        self.policy = policy
        self.exploration = exploration

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path | Checkpoint, exploration: ExplorationSpec | None = None) -> Agent:
        """From an SFT checkpoint (fresh noise and value heads) or an agent checkpoint (all)."""
        ckpt = path if isinstance(path, Checkpoint) else load_checkpoint(path)
        saved = ckpt.extra.get("exploration")
        if exploration is None:
            exploration = ExplorationSpec.from_dict(saved) if saved else ExplorationSpec()
        model = TransformerFlow(ckpt.model_config)
        agent = cls(model, ckpt.stats, ckpt.policy, exploration)
        decoder = {k: v for k, v in ckpt.weights.items() if not k.startswith(EXTRA_PREFIXES)}
        load_weights_strict(model, decoder, source=str(ckpt.path))
        extras = {k: v for k, v in ckpt.weights.items() if k.startswith(EXTRA_PREFIXES)}
        if extras and saved == exploration.to_dict():
            agent.load_tensors({**{f"model.{k}": v for k, v in decoder.items()}, **extras})
        return agent

    @classmethod
    def from_config(cls, config: dict) -> Agent:
        """An agent with fresh weights from `config_dict()` output (e.g. a weight store's config)."""
        try:
            model = TransformerFlow(FlowModelConfig(**config["model"]))
            policy = PolicyConfig(**config["policy"])
            stats = NormStats.from_dict(config["stats"])
            exploration = ExplorationSpec.from_dict(config["exploration"])
        except (KeyError, TypeError) as e:
            raise ValueError(f"not an agent config (model, policy, stats, exploration): {e!r}") from None
        return cls(model, stats, policy, exploration)

    # -- tensors ---------------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}

    def load_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        load_weights_strict(self, tensors, source="agent tensors")

    def config_dict(self) -> dict:
        return {"model": self.model.config.to_dict(), "policy": asdict(self.policy),
                "exploration": self.exploration.to_dict(), "stats": self.stats.to_dict()}  # fmt: skip

    def save(self, path: str | Path, *, step: int, extra: dict | None = None, **train_state) -> Path:
        own = self.tensors()
        extras = {k: v for k, v in own.items() if not k.startswith("model.")}
        return save_checkpoint(
            path, model=self.model, policy=self.policy, stats=self.stats, step=step,
            extra={**(extra or {}), "exploration": self.exploration.to_dict()}, extra_weights=extras, **train_state,
        )  # fmt: skip

    # -- acting ----------------------------------------------------------------------------
    def observation(self, obs: dict[str, np.ndarray]) -> Observation:
        state = obs["state"]
        if state.shape[-1] != self.stats.obs_dim:
            raise ValueError(f"obs.state has {state.shape[-1]} dims, the policy expects {self.stats.obs_dim}")
        device = next(self.parameters()).device
        rgb = torch.from_numpy(obs["rgb"]).to(device) if "rgb" in obs else None
        return Observation(state=torch.from_numpy(self.stats.normalize_obs(state)).to(device), rgb=rgb)

    @torch.no_grad()
    def act(
        self, obs: dict[str, np.ndarray], *, generator: torch.Generator | None = None, explore: bool = True
    ) -> tuple[np.ndarray, Sampled]:
        """(chunk [N, C, D] in env units, the Sampled record in the policy's action space)."""
        ctx = self.model.encode(self.observation(obs))
        sampled = self.scheme.sample(self.model, ctx, generator, explore=explore)
        return self.stats.unnormalize_action(sampled.action.cpu().numpy()), sampled
