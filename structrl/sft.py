"""Flow-matching behaviour cloning (SFT) of a flow policy on demonstrations.

`train_sft` is a plain loop: it reads demos, trains, and writes checkpoints; it reports progress
through a callback and never prints. Resuming reloads weights, optimiser, step and RNG state,
so a resumed run continues exactly where the interrupted one stopped.

The policy is the small decoder ("transformer_flow", sized by `ModelSize`) or a VLA preset
(`structrl.models.vla.VLA_PRESETS`: pi0-tiny, pi05-tiny, pi0, pi05) built through the model
registry; both train on the same loss (`structrl.flow.flow_matching_loss`) in the same loop, a
VLA's observation adding each pair's camera frames and its task's instruction as the prompt
(the model's own `preprocess_images` takes the frames to its input). Several demo directories
(a VLA only: the small decoder reads no instruction) train one multi-task policy: every task is
normalised with its own statistics (`SFTData`), its state zero-padded to the widest task's, and
the checkpoint records each task's statistics (`Checkpoint.for_task`). The state is z-scored,
except for a family whose model reads it on [-1, 1] (`state_norm_of`: pi0.5, whose prompt holds
it as bins): its 1st and 99th percentiles then go to -1 and 1, as openpi and LeRobot normalise
pi0.5's state; the actions follow --action-norm either way.

`--init-from CKPT` starts a VLA from an existing pi0 / pi0.5 checkpoint instead of a preset's
random weights (an imported openpi / LeRobot one, or one of our SFT / PPO checkpoints): the model
is the checkpoint's family and config met with the demos' widths (`structrl.sft_init`), loaded
with its weights strictly. A run's own latest checkpoint (resuming) takes precedence over it;
the init's weights are then not read, and otherwise they are held only while they are copied
into the model.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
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
    same_model,
    save_checkpoint,
)
from structrl.data.dataset import ChunkBatch, DemoSet, load_demos, make_chunk_batch
from structrl.data.normalize import NormStats, quantile_stats
from structrl.flow import flow_matching_loss, sample_flow_time
from structrl.models.base import FlowModel, Observation
from structrl.models.registry import DEFAULT_FAMILY, FAMILIES, build_model, family_of
from structrl.models.state_flow import FlowModelConfig
from structrl.models.vla import VLA_PRESETS, WordTokenizer, preset_family, vla_preset, word_vocabulary
from structrl.sft_init import InitCheckpoint, load_init, model_config_from, parse_camera_map
from structrl.train_state import GENERATOR, optimizer_tensors, restore_optimizer, save_as_latest

SMALL_POLICY = DEFAULT_FAMILY  # the small decoder's family name is also its --policy name
DEFAULT_CHUNK_SIZE = 5
DEFAULT_DENOISE_STEPS = 4


@dataclass(frozen=True)
class ModelSize:
    width: int = 128
    depth: int = 3
    heads: int = 4


@dataclass(frozen=True)
class SFTConfig:
    demos: tuple[str, ...] = ("data/demos/PushCube-v1",)
    """Demo directories (or ManiSkill .h5 files); several train one multi-task VLA, whose first task
    is the checkpoint's default."""
    out_dir: str = "runs/sft/PushCube-v1"
    policy: str = SMALL_POLICY
    """transformer_flow (the small decoder, sized by --model.*) or a VLA preset: pi0-tiny, pi05-tiny,
    pi0, pi05 (random weights; the demos must record camera frames). Not with --init-from."""
    init_from: str | None = None
    """A pi0 / pi0.5 checkpoint to start from (its family, config and weights): one that
    `structrl import-checkpoint` wrote, or an SFT / PPO checkpoint (a directory or a `latest` file)."""
    camera_map: tuple[str, ...] = ()
    """With --init-from: DEMO=CHECKPOINT camera names (e.g. base=base_0_rgb hand=left_wrist_0_rgb);
    an unmapped demo camera keeps its name. The trained model reads the demos' names."""
    image_size: int | None = None  # a VLA's image side (None: the preset's or --init-from's); the demos' size
    train_vlm: bool = False  # a VLA: train the vision tower and language model too (default: frozen)
    chunk_size: int | None = None
    """Actions per chunk (None: 5, or --init-from's, which a given value must equal); a VLA preset's
    own (e.g. pi0's 50) is replaced by it."""
    denoise_steps: int | None = None  # the policy's T (None: 4, or --init-from's)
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
    action_norm: str = "zscore"
    """zscore: the demos' per-dimension mean / std (a noise scale is then in units of each
    dimension's demo spread, as in the paper's normalised action spaces); none: controller units"""
    obs_noise: float = 0.0  # std of Gaussian noise on the normalised state per training sample (padded dims too)
    resume: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.demos, str):  # one directory, as a Python caller may pass it
            object.__setattr__(self, "demos", (self.demos,))
        object.__setattr__(self, "demos", tuple(self.demos))
        if not self.demos:
            raise ValueError("SFTConfig.demos needs at least one demo directory")
        if self.policy != SMALL_POLICY and self.policy not in VLA_PRESETS:
            raise ValueError(f"SFTConfig.policy must be {SMALL_POLICY} or a VLA preset ({', '.join(VLA_PRESETS)}), "
                             f"got {self.policy!r}")  # fmt: skip
        object.__setattr__(self, "camera_map", tuple(self.camera_map))
        if self.init_from is not None and self.policy != SMALL_POLICY:
            raise ValueError(f"SFTConfig.policy: --init-from builds the model from its checkpoint (family, sizes and "
                             f"weights); leave --policy {self.policy} out")  # fmt: skip
        if self.camera_map and self.init_from is None:
            raise ValueError("SFTConfig.camera_map maps the demos' cameras to --init-from's; give --init-from")
        parse_camera_map(self.camera_map)
        if len(self.demos) > 1 and not self.is_vla:
            raise ValueError(f"SFTConfig.demos: several demo directories train a multi-task VLA (--policy "
                             f"{', '.join(VLA_PRESETS)}); {SMALL_POLICY} reads no instruction")  # fmt: skip
        if self.image_size is not None and not self.is_vla:
            raise ValueError(f"SFTConfig.image_size sizes a VLA's images; {SMALL_POLICY} reads the state")
        for name in ("chunk_size", "denoise_steps", "steps", "batch_size", "checkpoint_every"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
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

    @property
    def is_vla(self) -> bool:
        return self.policy != SMALL_POLICY or self.init_from is not None

    @property
    def family(self) -> str:
        """The model registry's family of `policy` (with --init-from: `load_init(...).family`)."""
        if self.init_from is not None:
            raise ValueError("SFTConfig.family: with --init-from the family is the checkpoint's")
        return preset_family(self.policy) if self.is_vla else SMALL_POLICY

    @property
    def source(self) -> str:
        """The flag that names the model, as errors quote it."""
        return f"--init-from {self.init_from}" if self.init_from is not None else f"--policy {self.policy}"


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


@dataclass
class TaskDemos:
    """One task's demonstrations (every directory of that task) and its own statistics."""

    task: str
    demos: DemoSet
    stats: NormStats
    paths: list[str]


@dataclass
class SFTData:
    """The pairs SFT samples from (every task's, each normalised with its own statistics and,
    for a VLA, its state zero-padded to `state_dim`) and what the model is built for."""

    batch: ChunkBatch
    tasks: list[TaskDemos]  # in --demos order: the first is the checkpoint's task
    control_mode: str
    state_dim: int
    action_dim: int
    obs_mode: str  # the recorded mode: "rgb" demos hold the rgb mode's state vector

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.tasks[0].demos.cameras

    @property
    def image_size(self) -> int | None:
        return self.tasks[0].demos.image_size

    def task_record(self) -> dict:
        """What the checkpoint records of each task (`Checkpoint.tasks`, `Checkpoint.for_task`)."""
        return {t.task: {"instruction": t.demos.instruction, "stats": t.stats.to_dict(), "demos": t.paths,
                         "num_demos": len(t.demos.trajectories)} for t in self.tasks}  # fmt: skip


def state_norm_of(family: str) -> str:
    """How SFT normalises the state of `family`: its model class's `STATE_NORM` ("quantiles" for
    pi0.5, which reads the state as bins over [-1, 1]), else "zscore"."""
    return getattr(FAMILIES[family].model, "STATE_NORM", "zscore")


def load_sft_data(cfg: SFTConfig, *, chunk_size: int | None = None, state_norm: str = "zscore") -> SFTData:
    """Every --demos directory, grouped by task and checked against the policy: one control mode;
    for a VLA, frames of the same cameras at one size everywhere (`model_config` checks that size).
    Pairs are cut at `chunk_size` (None: `cfg.chunk_size`, else 5). `state_norm`: "zscore" (the
    demos' statistics) or "quantiles" (each task's state q01 / q99 onto [-1, 1],
    `quantile_stats`, over the states the pairs are cut at); the actions' follow `cfg.action_norm`."""
    if state_norm not in ("zscore", "quantiles"):
        raise ValueError(f"state normalisation must be 'zscore' or 'quantiles', got {state_norm!r}")
    chunk_size = chunk_size or cfg.chunk_size or DEFAULT_CHUNK_SIZE
    by_task: dict[str, TaskDemos] = {}
    modes: dict[str, str] = {}
    for path in cfg.demos:
        demos = load_demos(path, max_trajectories=cfg.max_demos, images=cfg.is_vla)
        if demos.task is None or demos.control_mode is None:
            raise ValueError(f"{path} does not say which task and control mode it was recorded in")
        modes[path] = demos.control_mode
        if cfg.is_vla:
            _check_images(cfg, path, demos, first=next(iter(by_task.values()), None))
        if demos.task in by_task:  # a second directory of the task: its statistics cover both
            t = by_task[demos.task]
            merged = DemoSet(t.demos.trajectories + demos.trajectories, t.demos.stats, t.demos.meta)
            trajs = merged.trajectories
            fitted = NormStats.fit(np.concatenate([x.obs[: len(x.actions)] for x in trajs]),
                                   np.concatenate([x.actions for x in trajs]))  # fmt: skip
            by_task[demos.task] = TaskDemos(demos.task, merged, fitted, [*t.paths, str(path)])
        else:
            by_task[demos.task] = TaskDemos(demos.task, demos, demos.stats, [str(path)])
    if len(set(modes.values())) > 1:
        raise ValueError("SFTConfig.demos: every directory must share one control mode, got "
                         + ", ".join(f"{p}: {m}" for p, m in modes.items()))  # fmt: skip
    tasks = [replace(t, stats=_state_stats(t, state_norm).with_action_norm(cfg.action_norm))
             for t in by_task.values()]  # fmt: skip
    widths = {t.stats.action_dim for t in tasks}
    if len(widths) > 1:
        raise ValueError(f"SFTConfig.demos: the tasks' action widths differ ({sorted(widths)})")
    state_dim = max(t.stats.obs_dim for t in tasks)
    pad_to = state_dim if cfg.is_vla else None
    batches = [make_chunk_batch(replace(t.demos, stats=t.stats), chunk_size, state_dim=pad_to) for t in tasks]
    first = tasks[0].demos
    recorded = first.meta.get("env_info", {}).get("env_kwargs", {}).get("obs_mode")
    obs_mode = "rgb" if recorded == "rgb" else "state"
    return SFTData(batch=ChunkBatch.concatenate(batches), tasks=tasks, control_mode=first.control_mode,
                   state_dim=state_dim, action_dim=widths.pop(), obs_mode=obs_mode)  # fmt: skip


def _state_stats(task: TaskDemos, state_norm: str) -> NormStats:
    """The task's statistics with the state's for `state_norm` (the actions' as they are)."""
    if state_norm == "zscore":
        return task.stats
    mean, std = quantile_stats(np.concatenate([x.obs[: len(x.actions)] for x in task.demos.trajectories]))
    return replace(task.stats, obs_mean=mean, obs_std=std)


def _check_images(cfg: SFTConfig, path: str, demos: DemoSet, *, first: TaskDemos | None) -> None:
    if not demos.has_images:
        raise ValueError(f"{cfg.source} reads camera images; {path} records none (record them with "
                         "`structrl demos --cameras base hand --image-size 64`)")  # fmt: skip
    if demos.instruction is None:
        raise ValueError(f"{cfg.source} reads the task's instruction; {path} names none")
    if first is not None and demos.cameras != first.demos.cameras:
        raise ValueError(f"SFTConfig.demos: {path} records cameras {list(demos.cameras)}, {first.paths[0]} "
                         f"{list(first.demos.cameras)}; every directory must record the same cameras")  # fmt: skip
    if first is not None and demos.image_size != first.demos.image_size:
        raise ValueError(f"SFTConfig.demos: {path} records {demos.image_size} px images, {first.paths[0]} "
                         f"{first.demos.image_size} px; every directory must record one image size")  # fmt: skip


def model_config(cfg: SFTConfig, data: SFTData, init: InitCheckpoint | None = None):
    """The config of the model `cfg.policy` (or the checkpoint `init`) names, for the data's widths
    and action groups."""
    from structrl.envs.groups import action_groups

    groups = action_groups(data.control_mode).to_dict()
    if init is not None:
        return model_config_from(cfg, data, init, groups)
    if not cfg.is_vla:
        size, chunk = cfg.model, cfg.chunk_size or DEFAULT_CHUNK_SIZE
        return FlowModelConfig(state_dim=data.state_dim, action_dim=data.action_dim, chunk_size=chunk,
                               width=size.width, depth=size.depth, heads=size.heads, groups=groups)  # fmt: skip
    from structrl.envs.instructions import TASK_INSTRUCTIONS

    instructions = [*TASK_INSTRUCTIONS.values(), *(t.demos.instruction for t in data.tasks)]
    words = word_vocabulary(instructions, pi05=cfg.family == "pi05")
    config = vla_preset(cfg.policy, action_dim=data.action_dim, state_dim=data.state_dim,
                        chunk_size=cfg.chunk_size or DEFAULT_CHUNK_SIZE, cameras=data.cameras, groups=groups,
                        freeze_vlm=not cfg.train_vlm, tokenizer=WordTokenizer(words).spec())  # fmt: skip
    if cfg.image_size is not None:
        config = replace(config, vision=replace(config.vision, image_size=cfg.image_size))
    if data.image_size != config.vision.image_size:
        raise ValueError(f"--policy {cfg.policy} reads {config.vision.image_size} px images, the demos are "
                         f"{data.image_size} px: record them with --image-size {config.vision.image_size}, or pass "
                         f"--image-size {data.image_size}")  # fmt: skip
    return config


def check_prompts(model: FlowModel, data: SFTData) -> None:
    """Every task's instruction tokenizes within the model's budget (pi0.5 counts its state)."""
    check = getattr(model, "check_prompt", None)
    if check is None:
        return
    start = 0
    for t in data.tasks:
        try:
            check(t.demos.instruction, data.batch.obs[start])
        except ValueError as e:
            raise ValueError(f"{t.task}'s instruction {t.demos.instruction!r}: {e}") from None
        start += sum(len(x.actions) for x in t.demos.trajectories)


class PairSampler:
    """The model input of sampled pairs: the state, and for a VLA the frames and the prompts."""

    def __init__(self, batch: ChunkBatch, *, vla: bool) -> None:
        self.obs = torch.from_numpy(batch.obs)
        self.chunks = torch.from_numpy(batch.chunks)
        self.pad = torch.from_numpy(batch.pad_mask)
        self.images = {c: torch.from_numpy(x) for c, x in batch.images.items()} if vla else None
        self.prompts = batch.prompts if vla else None

    def __len__(self) -> int:
        return len(self.obs)

    def observation(self, idx: torch.Tensor, state: torch.Tensor) -> Observation:
        if self.images is None:
            return Observation(state=state)
        rows = idx.numpy()
        return Observation(state=state, images={c: x[idx] for c, x in self.images.items()},
                           prompt=[str(p) for p in self.prompts[rows]])  # fmt: skip


def build_sft_model(
    cfg: SFTConfig, data: SFTData, init: InitCheckpoint | None = None, *, init_weights: bool = True
) -> FlowModel:
    """The model SFT trains: a preset's (seeded random weights) or, with `init`, the checkpoint's
    family and config for the data, with the checkpoint's weights loaded strictly (read from its
    file here and dropped once copied; `init_weights=False`: not read, for a run whose own
    checkpoint overwrites them). Every task's instruction is checked against its tokenizer and
    token budget."""
    family = init.family if init is not None else cfg.family
    config = model_config(cfg, data, init)
    torch.manual_seed(cfg.seed)
    model = build_model(family, config)
    if init is not None and init_weights:
        load_weights_strict(model, init.read_weights(), source=str(init.ckpt.path))
    check_prompts(model, data)
    return model


def _resume(latest: Path, model: FlowModel, optimizer: torch.optim.Optimizer, generator: torch.Generator) -> int:
    """Load the run's own latest checkpoint into the model, the optimiser and the generator and
    return its step; its tensors are the model's once this returns (nothing else holds them)."""
    ckpt = load_checkpoint(latest)
    family = family_of(model)
    if ckpt.family != family or not same_model(ckpt.model_config, model.config):
        raise CheckpointError(
            f"cannot resume from {latest}: its model config {ckpt.family} {ckpt.model_config} differs from "
            f"this run's {family} {model.config}"
        )
    load_weights_strict(model, ckpt.weights, source=str(latest))
    state = load_train_state(latest)
    if state is not None:
        tensors, scalars = state
        restore_optimizer(optimizer, tensors, scalars["optimizer"], "opt/")
        generator.set_state(tensors[GENERATOR])
    return ckpt.step


def train_sft(cfg: SFTConfig, *, on_step: Callable[[SFTProgress], None] | None = None) -> Path:
    """Train (or resume) and return the final checkpoint directory. Every input is checked before
    anything is written: a bad one is a ValueError naming it. A run's own latest checkpoint
    (resuming) takes precedence over `cfg.init_from`, which must still agree with it."""
    init = load_init(cfg)
    state_norm = state_norm_of(init.family if init is not None else cfg.family)
    data = load_sft_data(cfg, chunk_size=init.config.chunk_size if init is not None else None, state_norm=state_norm)
    latest = find_latest(cfg.checkpoint_dir) if cfg.resume else None
    model = build_sft_model(cfg, data, init, init_weights=latest is None)  # a resume overwrites them
    model_cfg = model.config
    primary = data.tasks[0]
    steps_t = cfg.denoise_steps or (init.ckpt.policy.denoise_steps if init is not None else DEFAULT_DENOISE_STEPS)
    policy_cfg = PolicyConfig(task=primary.task, control_mode=data.control_mode, denoise_steps=steps_t,
                              obs_mode=data.obs_mode)  # fmt: skip
    samples = PairSampler(data.batch, vla=cfg.is_vla)
    params = [p for p in model.parameters() if p.requires_grad]  # a frozen VLM is not the optimiser's
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    step = 0
    record = {"sft": _jsonable(asdict(cfg)), "num_demos": sum(len(t.demos.trajectories) for t in data.tasks),
              "num_pairs": len(samples), "tasks": data.task_record(), "state_norm": state_norm}  # fmt: skip
    if init is not None:
        record["sft"]["policy"] = None  # the model is the checkpoint's, not a preset's
        record["init_from"] = init.record(dict(zip(model_cfg.cameras, init.config.cameras, strict=True)))

    if latest is not None:
        step = _resume(latest, model, optimizer, generator)

    def save(at: int) -> Path:
        tensors, opt_scalars = optimizer_tensors(optimizer, "opt/")
        tensors[GENERATOR] = generator.get_state()
        write = partial(save_checkpoint, model=model, policy=policy_cfg, stats=primary.stats, step=at, extra=record,
                        train_tensors=tensors, train_scalars={"optimizer": opt_scalars})  # fmt: skip
        return save_as_latest(cfg.checkpoint_dir, at, write)

    model.train()
    n = len(samples)
    last = None
    while step < cfg.steps:
        for g in optimizer.param_groups:
            g["lr"] = cfg.lr * lr_factor(step, cfg)
        idx = torch.randint(0, n, (cfg.batch_size,), generator=generator)
        x0 = samples.chunks[idx]
        x1 = torch.randn(x0.shape, generator=generator)
        t = sample_flow_time(len(idx), generator=generator)
        state = samples.obs[idx]
        if cfg.obs_noise > 0:  # states near, not on, the demos: fewer compounding errors off them
            state = state + cfg.obs_noise * torch.randn(state.shape, generator=generator)
        ctx = model.encode(samples.observation(idx, state))
        loss = flow_matching_loss(model, ctx, x0, x1=x1, t=t, mask=samples.pad[idx]).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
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
