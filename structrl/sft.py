"""Flow-matching behaviour cloning (SFT) of a flow policy on demonstrations.

`train_sft` is a plain loop: it reads demos, trains, and writes checkpoints; it reports progress
through a callback and never prints. Resuming reloads weights, optimiser, step and RNG state,
so a resumed run continues exactly where the interrupted one stopped.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from structrl.checkpoint import (
    CheckpointError,
    PolicyConfig,
    find_latest,
    load_checkpoint,
    load_train_state,
    load_weights_strict,
    save_checkpoint,
)
from structrl.data.dataset import load_demos, make_chunk_batch
from structrl.flow import flow_matching_loss, sample_flow_time
from structrl.models.base import Observation
from structrl.models.registry import build_model
from structrl.models.state_flow import FlowModelConfig
from structrl.train_state import GENERATOR, optimizer_tensors, restore_optimizer, save_as_latest


@dataclass(frozen=True)
class ModelSize:
    width: int = 128
    depth: int = 3
    heads: int = 4


@dataclass(frozen=True)
class SFTConfig:
    demos: str = "data/demos/PushCube-v1"
    out_dir: str = "runs/sft/PushCube-v1"
    chunk_size: int = 5
    denoise_steps: int = 4
    model: ModelSize = field(default_factory=ModelSize)
    steps: int = 3000
    batch_size: int = 256
    lr: float = 3e-4
    min_lr_ratio: float = 0.05
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    checkpoint_every: int = 1000
    seed: int = 0
    max_demos: int | None = None  # use only the first N demos (few-shot)
    action_norm: str = "none"  # "none": controller units in [-1, 1]; "zscore": demo mean/std
    obs_noise: float = 0.0  # std of Gaussian noise on the normalised state per training sample
    resume: bool = True

    def __post_init__(self) -> None:
        for name in ("chunk_size", "denoise_steps", "steps", "batch_size", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"SFTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"SFTConfig.lr must be > 0, got {self.lr}")
        if self.action_norm not in ("none", "zscore"):
            raise ValueError(f"SFTConfig.action_norm must be 'none' or 'zscore', got {self.action_norm!r}")
        if not self.obs_noise >= 0:
            raise ValueError(f"SFTConfig.obs_noise must be >= 0, got {self.obs_noise}")
        if self.max_demos is not None and self.max_demos < 1:
            raise ValueError(f"SFTConfig.max_demos must be >= 1, got {self.max_demos}")

    @property
    def checkpoint_dir(self) -> Path:
        return Path(self.out_dir) / "checkpoints"


def lr_factor(step: int, cfg: SFTConfig) -> float:
    """Linear warm-up then cosine decay to min_lr_ratio."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


@dataclass
class SFTProgress:
    step: int
    loss: float
    lr: float


def train_sft(cfg: SFTConfig, *, on_step: Callable[[SFTProgress], None] | None = None) -> Path:
    """Train (or resume) and return the final checkpoint directory."""
    demos = load_demos(cfg.demos, max_trajectories=cfg.max_demos)
    if demos.task is None or demos.control_mode is None:
        raise ValueError(f"{cfg.demos} does not say which task and control mode it was recorded in")
    from structrl.envs.groups import action_groups

    groups = action_groups(demos.control_mode)
    demos.stats = demos.stats.with_action_norm(cfg.action_norm)
    batch = make_chunk_batch(demos, cfg.chunk_size)
    obs = torch.from_numpy(batch.obs)
    chunks = torch.from_numpy(batch.chunks)
    pad = torch.from_numpy(batch.pad_mask)

    family = "transformer_flow"  # the decoder ModelSize sizes
    model_cfg = FlowModelConfig(
        state_dim=obs.shape[-1],
        action_dim=chunks.shape[-1],
        chunk_size=cfg.chunk_size,
        width=cfg.model.width,
        depth=cfg.model.depth,
        heads=cfg.model.heads,
        groups=groups.to_dict(),
    )
    policy_cfg = PolicyConfig(task=demos.task, control_mode=demos.control_mode, denoise_steps=cfg.denoise_steps)
    torch.manual_seed(cfg.seed)
    model = build_model(family, model_cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    step = 0

    latest = find_latest(cfg.checkpoint_dir) if cfg.resume else None
    if latest is not None:
        ckpt = load_checkpoint(latest)
        if ckpt.family != family or ckpt.model_config != model_cfg:
            raise CheckpointError(
                f"cannot resume from {latest}: its model config {ckpt.family} {ckpt.model_config} differs from "
                f"this run's {family} {model_cfg}"
            )
        load_weights_strict(model, ckpt.weights, source=str(latest))
        state = load_train_state(latest)
        if state is not None:
            tensors, scalars = state
            restore_optimizer(optimizer, tensors, scalars["optimizer"], "opt/")
            generator.set_state(tensors[GENERATOR])
        step = ckpt.step

    def save(at: int) -> Path:
        tensors, opt_scalars = optimizer_tensors(optimizer, "opt/")
        tensors[GENERATOR] = generator.get_state()
        extra = {"sft": _jsonable(asdict(cfg)), "num_demos": len(demos.trajectories), "num_pairs": len(obs)}
        write = partial(save_checkpoint, model=model, policy=policy_cfg, stats=demos.stats, step=at, extra=extra,
                        train_tensors=tensors, train_scalars={"optimizer": opt_scalars})  # fmt: skip
        return save_as_latest(cfg.checkpoint_dir, at, write)

    model.train()
    n = len(obs)
    last = None
    while step < cfg.steps:
        for g in optimizer.param_groups:
            g["lr"] = cfg.lr * lr_factor(step, cfg)
        idx = torch.randint(0, n, (cfg.batch_size,), generator=generator)
        x0 = chunks[idx]
        x1 = torch.randn(x0.shape, generator=generator)
        t = sample_flow_time(len(idx), generator=generator)
        state = obs[idx]
        if cfg.obs_noise > 0:  # states near, not on, the demos: fewer compounding errors off them
            state = state + cfg.obs_noise * torch.randn(state.shape, generator=generator)
        ctx = model.encode(Observation(state=state))
        loss = flow_matching_loss(model, ctx, x0, x1=x1, t=t, mask=pad[idx]).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        if on_step is not None:
            on_step(SFTProgress(step=step, loss=loss.item(), lr=optimizer.param_groups[0]["lr"]))
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            last = save(step)
    return last if last is not None else find_latest(cfg.checkpoint_dir)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, np.generic):
        return d.item()
    return d
