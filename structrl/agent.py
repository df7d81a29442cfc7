"""An RL agent: a flow policy, its exploration scheme and a value head, shipped as one set of
tensors (to a weight store, a checkpoint, or a rollout worker).

Tensor names are prefixed: "model." (the flow decoder), "scheme." (noise parameters) and
"value." (the critic). A checkpoint written by the agent holds the decoder as its model weights
under the plain names an SFT checkpoint uses (so `FlowPolicy.from_checkpoint` reads either) and
the scheme and value tensors as its extra weights. The model is built through the model registry
from the family the checkpoint or config names.

A weight version (`versioned`, `load_versioned`) of an agent whose model has frozen parameters (a
VLA's frozen VLM) carries the other tensors only, with the frozen part's identity in its config
(`structrl.frozen_base`); the reader keeps its own frozen part after checking that identity.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from structrl.acting import act
from structrl.checkpoint import (
    Checkpoint,
    PolicyConfig,
    check_weights_strict,
    load_checkpoint,
    load_weights_strict,
    save_checkpoint,
)
from structrl.data.normalize import NormStats
from structrl.exploration import SIGMA_NORMALISED, ExplorationScheme, Sampled, default_sigma, make_scheme
from structrl.frozen_base import FROZEN_BASE, FrozenBase, merge
from structrl.models.base import FlowModel
from structrl.models.registry import DEFAULT_FAMILY, build_model, family_of
from structrl.models.value import ValueHead
from structrl.policy import observed_fields

if TYPE_CHECKING:
    from structrl.envs.maniskill import EnvSpec

MODEL_PREFIX = "model."


@dataclass(frozen=True)
class ExplorationSpec:
    """Which exploration method, at which base noise level, with which overrides (JSON-able), and
    optionally the number of denoising steps T to use instead of the checkpoint's (the agent then
    acts, trains and checkpoints at that T).

    The default sigma is z-scored actions' (SIGMA_NORMALISED); the level that suits a given policy
    is `structrl.exploration.default_sigma(its stats)`, which `Agent.from_checkpoint` and every
    command use when given none."""

    method: str = "structrl"
    sigma: float = SIGMA_NORMALISED
    overrides: tuple[tuple[str, object], ...] = ()
    denoise_steps: int | None = None

    def __post_init__(self) -> None:
        if self.denoise_steps is not None and self.denoise_steps < 1:
            raise ValueError(f"denoise_steps must be >= 1, got {self.denoise_steps}")

    def build(self, model: FlowModel, denoise_steps: int) -> ExplorationScheme:
        return make_scheme(self.method, model, denoise_steps=denoise_steps, sigma=self.sigma, **dict(self.overrides))

    def to_dict(self) -> dict:
        d = {"method": self.method, "sigma": self.sigma, "overrides": [list(kv) for kv in self.overrides]}
        return d if self.denoise_steps is None else {**d, "denoise_steps": self.denoise_steps}

    @classmethod
    def from_dict(cls, d: dict) -> ExplorationSpec:
        method = d["method"] if "method" in d else d["scheme"]  # "scheme": the key of older checkpoints
        return cls(method=method, sigma=float(d["sigma"]), overrides=tuple(tuple(kv) for kv in d.get("overrides", [])),
                   denoise_steps=d.get("denoise_steps"))  # fmt: skip


def saved_exploration(ckpt: Checkpoint) -> ExplorationSpec | None:
    """The exploration an agent checkpoint was saved with (its noise heads are trained for it);
    None for an SFT checkpoint."""
    saved = ckpt.extra.get("exploration")
    return ExplorationSpec.from_dict(saved) if saved else None


class Agent(nn.Module):
    def __init__(self, model: FlowModel, stats: NormStats, policy: PolicyConfig, exploration: ExplorationSpec) -> None:
        super().__init__()
        if exploration.denoise_steps is not None:
            policy = replace(policy, denoise_steps=exploration.denoise_steps)
        self.model = model
        self.scheme = exploration.build(model, policy.denoise_steps)
        self.value = ValueHead(model.context_dim)
        self.stats = stats
        self.policy = policy
        self.exploration = exploration
        self._frozen: tuple[tuple[str, ...], FrozenBase] | None = None  # (names, their identity), hashed once

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path | Checkpoint, exploration: ExplorationSpec | None = None) -> Agent:
        """From an SFT checkpoint (fresh noise and value heads) or an agent checkpoint (all, when
        `exploration` is the one it was saved with). `exploration` None: the one the checkpoint
        saved, else "structrl" at `default_sigma` of the checkpoint's action statistics."""
        ckpt = path if isinstance(path, Checkpoint) else load_checkpoint(path)
        saved = saved_exploration(ckpt)
        if exploration is None:
            exploration = saved or ExplorationSpec(sigma=default_sigma(ckpt.stats))
        agent = cls(ckpt.build_model(), ckpt.stats, ckpt.policy, exploration)
        if ckpt.extra_weights and saved == exploration:
            agent.load_tensors({**agent._model_tensors(), **ckpt.extra_weights})
        return agent

    @classmethod
    def from_config(cls, config: dict) -> Agent:
        """An agent with fresh weights from `config_dict()` output (e.g. a weight store's config)."""
        try:
            model = build_model(config.get("family", DEFAULT_FAMILY), config["model"])
            policy = PolicyConfig(**config["policy"])
            stats = NormStats.from_dict(config["stats"])
            exploration = ExplorationSpec.from_dict(config["exploration"])
        except (KeyError, TypeError) as e:
            raise ValueError(f"not an agent config (family, model, policy, stats, exploration): {e!r}") from None
        return cls(model, stats, policy, exploration)

    # -- tensors ---------------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}

    def _model_tensors(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if k.startswith(MODEL_PREFIX)}

    def load_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        load_weights_strict(self, tensors, source="agent tensors")
        self._frozen = None

    # -- weight versions -------------------------------------------------------------------
    def frozen_names(self) -> list[str]:
        """The tensor names of the model's parameters that do not train (a VLA's frozen VLM, the
        base weights under LoRA adapters); [] for the small decoder."""
        return sorted(MODEL_PREFIX + n for n, p in self.model.named_parameters(remove_duplicate=False)
                      if not p.requires_grad)  # fmt: skip

    def frozen_base(self, names: tuple[str, ...]) -> FrozenBase:
        """The identity of this agent's tensors at `names` (sorted), hashed on the first call and
        kept until `load_tensors` (training never changes a frozen tensor)."""
        if self._frozen is None or self._frozen[0] != names:
            own = self.state_dict()
            self._frozen = (names, FrozenBase.of({k: own[k] for k in names}))
        return self._frozen[1]

    def versioned(self) -> tuple[dict[str, torch.Tensor], dict]:
        """(tensors, config) of one weight version: every tensor and `config_dict()` when nothing
        is frozen (the small decoder), else the trainable share only, with the frozen part's
        identity as `config["frozen_base"]`."""
        names = tuple(self.frozen_names())
        if not names:
            return self.tensors(), self.config_dict()
        frozen = set(names)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items() if k not in frozen}
        return tensors, {**self.config_dict(), FROZEN_BASE: self.frozen_base(names).to_dict()}

    def load_versioned(
        self, tensors: dict[str, torch.Tensor], config: dict, *, base: Agent | None = None, source: str = "version"
    ) -> None:
        """Load a weight version (`versioned`'s output, e.g. from `WeightStore.load`). One over a
        frozen base takes the tensors it lacks from `base` (default this agent: the checkpoint it
        started from) once their identity equals the version's, else a ValueError naming both
        (nothing is loaded)."""
        if FROZEN_BASE not in config:
            self.load_tensors(tensors)
            return
        want = FrozenBase.from_dict(config[FROZEN_BASE])
        base = self if base is None else base
        names = tuple(base.frozen_names())  # a tensor missing for another reason fails the strict load below
        own = base.state_dict()
        have = base.frozen_base(names)
        merged = merge(tensors, {k: own[k] for k in names}, want, have=have, source=source)
        if base is self:  # the frozen part is in place already: copy the shipped tensors only
            check_weights_strict(own, merged, source="agent tensors")
            self.load_state_dict(tensors, strict=False)
        else:
            self.load_tensors(merged)
        self._frozen = (names, have)  # the frozen part is the base's, checked above

    def config_dict(self) -> dict:
        return {"family": family_of(self.model), "model": self.model.config.to_dict(), "policy": asdict(self.policy),
                "exploration": self.exploration.to_dict(), "stats": self.stats.to_dict()}  # fmt: skip

    def save(self, path: str | Path, *, step: int, extra: dict | None = None, **train_state) -> Path:
        """A checkpoint: the decoder as its model, the scheme and value tensors as extra weights."""
        extras = {k: v for k, v in self.tensors().items() if not k.startswith(MODEL_PREFIX)}
        return save_checkpoint(
            path, model=self.model, policy=self.policy, stats=self.stats, step=step,
            extra={**(extra or {}), "exploration": self.exploration.to_dict()}, extra_weights=extras, **train_state,
        )  # fmt: skip

    # -- acting ----------------------------------------------------------------------------
    def observe_in(self, spec: EnvSpec) -> EnvSpec:
        """`spec` observing what this policy reads (`structrl.policy.observed_fields`: a VLA's
        cameras at its image size in the rgb mode); its task, horizon and backend stay."""
        return replace(spec, **observed_fields(self.model, self.policy))

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    @torch.no_grad()
    def act(
        self, obs: dict, *, generator: torch.Generator | None = None, explore: bool = True
    ) -> tuple[np.ndarray, Sampled]:
        """(chunk [N, C, D] in env units, the Sampled record in the policy's action space), by the
        act path (`structrl.acting.act`) with this agent's scheme."""
        out = act(self.model, self.stats, self.scheme, obs, generator=generator, explore=explore, device=self._device())
        return out.action, out.sampled
