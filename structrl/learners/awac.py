"""The AWAC update on chunk transitions from a replay (no IO, no Redis): see `structrl.algos.awac`
for the losses.

`AWACLearner.update(batch, actor=...)` makes one critic update (twin Q to the chunk-level target,
V to the expectile of the target Q, Polyak-averaged targets) and, when `actor`, one actor update
on the same minibatch: the log-prob of the stored chunk under the current policy, decoded in one
Euler step (T = 1) from the stored latent x1, weighted by exp(A / beta). A minibatch is the
replay's numpy columns (obs_state, next_obs_state, action in env units, rewards [B, C], steps,
done, latent, has_latent; for a VLA also each camera's frames of both observations and the
prompt, `structrl.transitions`). `train_state()` / `load_train_state()` carry the critic, its
target, both optimisers and the generator through a checkpoint, so a restored learner takes the
same next step to the bit.

A VLA (pi0 / pi0.5) trains its action expert (with the VLM frozen, its default): the critic
reads the pooled VLM prefix of o_t and o_{t+C} (`FlowModel.critic_features`, encoded without
gradients) and the state; o_t's prefix cache is encoded once per minibatch and, with a frozen VLM
(`FlowModel.context_frozen`), serves the actor's last-step replay as well, so gradients reach the
expert and the projections around it and never the VLM. The optimiser holds the trainable
parameters only.

With a frozen VLM the pooled features are a function of the stored observation alone, so the
learner keeps them in a `FeatureCache` of `feature_cache_bytes`, keyed by the transition's
content (`transition_keys`: a digest of its state, action, latent, rewards, prompt and a sample of
its frames, so a key never depends on where or when the replay stored the row): o_{t+C} is
encoded only the first time its transition is drawn, and a critic-only update (the warm-up)
whose o_t's are all cached encodes nothing. The actor's step still encodes o_t, whose whole
prefix cache it reads.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from structrl.acting import model_input
from structrl.agent import Agent, ExplorationSpec
from structrl.algos.awac import AWACConfig, ChunkCritic, actor_loss, critic_losses, make_target, polyak_update, q_target
from structrl.checkpoint import load_checkpoint
from structrl.device import bf16_matmul_speedup
from structrl.exploration import Sampled
from structrl.models.base import Context, Observation
from structrl.train_state import (
    GENERATOR,
    module_tensors,
    optimizer_tensors,
    restore_module,
    restore_optimizer,
    snapshot,
)
from structrl.transitions import PROMPT, PROMPT_LEN, image_field, unpack_prompts

log = logging.getLogger(__name__)

CriticPrecision = Literal["float32", "bfloat16"]
CRITIC_PRECISIONS = {"float32": None, "bfloat16": torch.bfloat16}  # name -> autocast dtype


@dataclass(frozen=True)
class AWACUpdateConfig:
    """The AWAC update's settings: the losses, the learning rates, the gradient clip, the critic's width."""

    loss: AWACConfig = field(default_factory=AWACConfig)
    actor_lr: float = 3e-5
    critic_lr: float = 3e-4
    grad_clip: float = 1.0
    critic_hidden: int = 256
    # a frozen VLA's pooled features kept by transition (0: none); 1 GiB holds 131k observations at
    # pi0's width (2048 floats), 4M at the tiny presets'
    feature_cache_bytes: int = 1 << 30
    # the dtype of the critic's matrix products (its forward and backward, online and target);
    # its weights, optimiser, losses and outputs stay float32, and the actor's update is float32.
    # "bfloat16" is for a CPU with AVX512-BF16 or AMX, or a GPU (docs/RESULTS.md, "Replay")
    critic_precision: CriticPrecision = "float32"

    def __post_init__(self) -> None:
        if not (self.actor_lr >= 0 and self.critic_lr >= 0 and self.grad_clip > 0 and self.critic_hidden >= 1):
            raise ValueError("need actor_lr, critic_lr >= 0, grad_clip > 0 and critic_hidden >= 1")
        if self.feature_cache_bytes < 0:
            raise ValueError(f"feature_cache_bytes must be >= 0, got {self.feature_cache_bytes}")
        if self.critic_precision not in CRITIC_PRECISIONS:
            known = list(CRITIC_PRECISIONS)
            raise ValueError(f"critic_precision must be one of {known}, got {self.critic_precision!r}")


FEATURE_KEY_FIELDS = ("obs_state", "next_obs_state", "action", "latent", "rewards", "steps", "done", PROMPT,
                      PROMPT_LEN)  # fmt: skip


def transition_keys(batch: dict[str, np.ndarray], cameras: tuple[str, ...]) -> list[int]:
    """One 64-bit key per row of a replay minibatch, a digest of what identifies the transition: its
    record fields (the state, the executed chunk, the stored latent x1, the rewards, the prompt)
    and every 8th pixel row and column of each camera's frames of both observations. Equal rows
    give equal keys wherever they were stored; two different transitions share one with
    probability about 2^-64."""
    import hashlib

    names = [f for f in FEATURE_KEY_FIELDS if f in batch]
    names += [image_field(c, next_obs=nxt) for c in cameras for nxt in (False, True)]
    n = len(batch[names[0]])
    parts = []
    for f in names:
        x = np.asarray(batch[f])
        if f.startswith(("obs_images/", "next_obs_images/")):
            x = x[:, ::8, ::8]
        parts.append(np.ascontiguousarray(x).reshape(n, -1).view(np.uint8))
    rows = np.concatenate(parts, axis=1)
    return [int.from_bytes(hashlib.blake2b(r.tobytes(), digest_size=8).digest(), "little") for r in rows]


class FeatureCache:
    """Feature vectors [width] float32 by (key, which observation), in one host-memory array of at
    most `max_bytes` that grows by doubling; the least recently used entry gives its row up first.
    `which` is 0 for o_t, 1 for o_{t+C}. `nbytes` is the array's size (the memory it holds)."""

    def __init__(self, max_bytes: int, width: int) -> None:
        self.width = width
        self.max_rows = max(1, max_bytes // (4 * width))
        self.rows = torch.empty(0, width)
        self.hits = self.misses = 0
        self._where: OrderedDict[tuple[int, int], int] = OrderedDict()  # key -> row of self.rows

    def __len__(self) -> int:
        return len(self._where)

    @property
    def nbytes(self) -> int:
        return self.rows.numel() * self.rows.element_size()

    def get(self, keys: list[int], which: int) -> list[torch.Tensor | None]:
        """The cached vector per key (a row of the array, not a copy), None where there is none;
        counts hits and misses."""
        out: list[torch.Tensor | None] = []
        for k in keys:
            i = self._where.get((k, which))
            if i is not None:
                self._where.move_to_end((k, which))
                out.append(self.rows[i])
            else:
                out.append(None)
        hits = sum(x is not None for x in out)
        self.hits, self.misses = self.hits + hits, self.misses + len(out) - hits
        return out

    def put(self, keys: list[int], which: int, features: torch.Tensor) -> None:
        """Keep row j of `features` [n, width] under keys[j], evicting the least recently used."""
        features = features.detach().to("cpu", torch.float32)
        for k, x in zip(keys, features, strict=True):
            if (k, which) in self._where:
                continue
            if len(self._where) < self.rows.shape[0]:
                i = len(self._where)
            elif self.rows.shape[0] < self.max_rows:
                i = self.rows.shape[0]
                grown = torch.empty(min(self.max_rows, max(64, 2 * i)), self.width)
                grown[:i] = self.rows
                self.rows = grown
            else:
                _, i = self._where.popitem(last=False)
            self.rows[i] = x
            self._where[(k, which)] = i

    def clear(self) -> None:
        self._where.clear()
        self.rows = torch.empty(0, self.width)


def t1_agent(checkpoint: str, exploration: ExplorationSpec) -> Agent:
    """The checkpoint's policy decoded in one Euler step (the stored latent is then x1)."""
    ckpt = load_checkpoint(checkpoint)
    ckpt.policy = dataclasses.replace(ckpt.policy, denoise_steps=1)
    return Agent.from_checkpoint(ckpt, exploration)


class AWACLearner:
    """Critic and actor updates on numpy minibatches from the replay (the process-free part)."""

    def __init__(
        self, agent: Agent, cfg: AWACUpdateConfig, *, device: str | torch.device = "cpu", seed: int = 0
    ) -> None:
        # a VLA's named cameras (and its prompt) are what its minibatches carry besides the state
        self.cameras = tuple(getattr(agent.model, "cameras", ()))
        if agent.model.image_size is not None and not self.cameras:
            raise ValueError("the AWAC learner reads state observations or a VLA's named cameras; this policy reads "
                             "the small decoder's rgb image")  # fmt: skip
        if agent.policy.denoise_steps != 1:
            raise ValueError(f"AWAC decodes with T = 1 from the stored x1, got T = {agent.policy.denoise_steps}")
        self.cfg = cfg
        self.device = torch.device(device)
        self.agent = agent.to(self.device)
        model = agent.model
        self.critic = ChunkCritic(model.critic_dim, agent.stats.obs_dim, model.action_dim,
                                  hidden=cfg.critic_hidden).to(self.device)  # fmt: skip
        self.target = make_target(self.critic)
        if cfg.critic_precision == "bfloat16" and self.device.type == "cpu":
            self._check_cpu_bf16()
        # the trainable parameters only: a VLA's frozen VLM is none of them
        trainable = [p for p in agent.model.parameters() if p.requires_grad]
        actor_params = trainable + list(agent.scheme.parameters())
        self.actor_opt = torch.optim.Adam(actor_params, lr=cfg.actor_lr, fused=True)  # as in PPOLearner
        self._critic_params = list(self.critic.parameters())
        self.critic_opt = torch.optim.Adam(self._critic_params, lr=cfg.critic_lr, fused=True)
        self.generator = torch.Generator().manual_seed(seed)
        self.critic_updates = 0
        self.actor_updates = 0
        cacheable = bool(self.cameras) and model.context_frozen and cfg.feature_cache_bytes > 0
        self.feature_cache = FeatureCache(cfg.feature_cache_bytes, model.critic_dim) if cacheable else None

    def _check_cpu_bf16(self) -> None:
        """Measure a bf16 product of the critic's shape against float32 (a few ms) and warn where
        bf16 is not faster: the CPU flags do not tell (`bf16_matmul_speedup`)."""
        first = self.critic.q_heads[0][0]
        shape = (256, first.in_features, 2 * first.out_features)  # a minibatch through both Q heads' first layer
        speedup = bf16_matmul_speedup(*shape)
        where = f"[{shape[0]}, {shape[1]}] x [{shape[1]}, {shape[2]}]"
        if speedup < 1.0:
            log.warning(f"critic_precision bfloat16: a bf16 product ran at {speedup:.2f}x float32's speed on this CPU "
                        f"({where}, measured now), so the critic's update will be slower than in float32")  # fmt: skip
        else:
            log.info(f"critic_precision bfloat16: bf16 products at {speedup:.2f}x float32's speed here ({where})")

    # -- batches ----------------------------------------------------------------------------
    def _tensors(self, batch: dict[str, np.ndarray]) -> dict:
        """The minibatch as tensors on the device; a VLA's also holds the model inputs of o_t and
        o_{t+C} ("obs", "next_obs": `Observation`s with the frames by camera and the prompts)."""
        stats = self.agent.stats
        t = lambda x, dtype=torch.float32: torch.as_tensor(x, dtype=dtype, device=self.device)  # noqa: E731
        latent = t(batch["latent"])
        # a transition without a latent (a human chunk sent on its own) gets a fresh x1
        missing = ~torch.as_tensor(batch["has_latent"], device=self.device)
        if missing.any():
            fresh = torch.randn(latent.shape, generator=self.generator).to(self.device)
            latent = torch.where(missing[:, None, None], fresh, latent)
        out = {
            "state": t(stats.normalize_obs(batch["obs_state"])),
            "next_state": t(stats.normalize_obs(batch["next_obs_state"])),
            "action": t(stats.normalize_action(batch["action"])),  # executed chunk, policy space
            "rewards": t(batch["rewards"]),
            "steps": t(batch["steps"], torch.long),
            "terminal": t(batch["done"], torch.bool),
            "latent": latent,
        }
        if self.cameras:
            out["obs"], out["next_obs"] = self._observations(batch)
        return out

    def _observations(self, batch: dict[str, np.ndarray]) -> tuple[Observation, Observation]:
        """A VLA's model inputs of o_t and o_{t+C}: the state as the model reads it (normalised,
        padded to a multi-task model's width), each camera's frames and the transition's prompt."""
        fields = [PROMPT, PROMPT_LEN] + [image_field(c, next_obs=n) for n in (False, True) for c in self.cameras]
        missing = [f for f in fields if f not in batch]
        if missing:
            raise ValueError(f"the minibatch lacks {missing}: this policy reads cameras {list(self.cameras)} and a "
                             "prompt (transitions posted without them?)")  # fmt: skip
        prompts = unpack_prompts(batch[PROMPT], batch[PROMPT_LEN])
        model, stats = self.agent.model, self.agent.stats

        def observation(state: str, *, next_obs: bool) -> Observation:
            obs = {"state": batch[state], "prompt": prompts,
                   "images": {c: batch[image_field(c, next_obs=next_obs)] for c in self.cameras}}  # fmt: skip
            return model_input(stats, obs, self.device, state_dim=model.state_dim)

        return observation("obs_state", next_obs=False), observation("next_obs_state", next_obs=True)

    # -- updates ----------------------------------------------------------------------------
    def _features(self, obs: Observation, keys: list[int] | None, which: int) -> torch.Tensor:
        """A VLA's critic features of `obs` (no gradients; the VLM's part of the encode is all they
        read): with `keys`, cached rows from the cache and the others encoded (only those rows)."""
        model, cache = self.agent.model, self.feature_cache
        if cache is None or keys is None:
            return model.critic_features(model.encode_prefix(obs))
        got = cache.get(keys, which)
        missing = [i for i, x in enumerate(got) if x is None]
        if missing:
            fresh = model.critic_features(model.encode_prefix(obs.rows(torch.as_tensor(missing))))
            fresh = fresh.detach().to("cpu", torch.float32)  # one copy off the device, as the cache holds it
            cache.put([keys[i] for i in missing], which, fresh)
            for i, x in zip(missing, fresh, strict=True):
                got[i] = x
        return torch.stack(got).to(self.device)  # one copy onto the device, not one per row

    def _critic_precision(self) -> contextlib.AbstractContextManager:
        dtype = CRITIC_PRECISIONS[self.cfg.critic_precision]
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=dtype)

    def update(self, batch: dict[str, np.ndarray], *, actor: bool) -> dict[str, float]:
        """One critic update and, when `actor`, one actor update on the same minibatch."""
        b = self._tensors(batch)
        cfg = self.cfg.loss
        n = b["state"].shape[0]
        model = self.agent.model
        ctx = None  # o_t's context, when the actor step can reuse it
        keys = transition_keys(batch, self.cameras) if self.feature_cache is not None else None
        with torch.no_grad():
            # the observation features of o_t and o_{t+C} (cached features: the critic never trains
            # the encoder), then the target's embedding of both in one product
            states = torch.cat([b["state"], b["next_state"]])
            if self.cameras:  # a VLA: o_t's prefix cache is kept for the actor, o_{t+C}'s is only pooled
                if actor and model.context_frozen:  # the actor reads o_t's whole prefix cache
                    ctx = model.encode(b["obs"])
                    obs_features = model.critic_features(ctx)
                    if keys is not None:
                        self.feature_cache.put(keys, 0, obs_features)
                else:
                    obs_features = self._features(b["obs"], keys, 0)
                features = torch.cat([obs_features, self._features(b["next_obs"], keys, 1)])
            else:  # in one encoder call
                features = model.critic_features(model.encode(Observation(state=states)))
            inputs = torch.cat([features, states], dim=-1)
            with self._critic_precision():
                target_embedding = self.target.embed(inputs)
                v_next = self.target.value_of(target_embedding[n:])
                q_min = self.target.twin_q(target_embedding[:n], b["action"]).amin(dim=-1)
            y = q_target(b["rewards"], b["steps"], b["terminal"], v_next, cfg.gamma)
        with self._critic_precision():  # V and Q come out float32 (ChunkCritic), the losses are float32
            embedding = self.critic.embed(inputs[:n])  # one trunk pass for V and both Q heads
            q = self.critic.twin_q(embedding, b["action"])
            v = self.critic.value_of(embedding)
        terms = critic_losses(q[:, 0], q[:, 1], v, q_min, y, cfg)
        self.critic_opt.zero_grad(set_to_none=True)
        (terms.loss_q + terms.loss_v).backward()
        critic_norm = torch.nn.utils.clip_grad_norm_(self._critic_params, self.cfg.grad_clip, foreach=True)
        self.critic_opt.step()
        polyak_update(self.target, self.critic, cfg.tau_target)
        self.critic_updates += 1
        out = {"loss_q": terms.loss_q.item(), "loss_v": terms.loss_v.item(), "critic_grad_norm": critic_norm.item(),
               **{k: x.item() for k, x in terms.diagnostics.items()}}  # fmt: skip
        if actor:
            out.update(self._actor_step(b, q_min - v.detach(), ctx=ctx))
        return out

    def _actor_step(self, b: dict, advantage: torch.Tensor, *, ctx: Context | None = None) -> dict[str, float]:
        """The actor update on `b`; `ctx`: o_t's context encoded without gradients, which a model
        whose context is frozen can reuse (else o_t is encoded again, with gradients)."""
        agent = self.agent
        if ctx is None:
            ctx = agent.model.encode(b["obs"] if "obs" in b else Observation(state=b["state"]))
        n = b["action"].shape[0]
        zeros = torch.zeros(n, device=self.device)
        stored = Sampled(action=b["action"], clean=b["action"], latent=b["latent"],
                         latent_index=torch.zeros(n, dtype=torch.long, device=self.device), log_prob=zeros,
                         sigma=torch.zeros_like(b["action"]))  # fmt: skip
        ev = agent.scheme.evaluate(agent.model, ctx, stored)
        terms = actor_loss(ev.log_prob, advantage, self.cfg.loss)
        self.actor_opt.zero_grad(set_to_none=True)
        terms.loss.backward()
        params = [p for g in self.actor_opt.param_groups for p in g["params"]]
        actor_norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        self.actor_opt.step()
        self.actor_updates += 1
        out = {"loss_actor": terms.loss.detach().item(), "actor_grad_norm": float(actor_norm),
               "sigma_mean": float(ev.sigma.detach().mean())}  # fmt: skip
        return out | {k: float(v) for k, v in terms.diagnostics.items()}

    # -- state ------------------------------------------------------------------------------
    def train_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """(tensors, JSON scalars) to resume from: critic, targets, both optimisers, generator, counters."""
        tensors: dict[str, torch.Tensor] = {}
        scalars: dict = {"critic_updates": self.critic_updates, "actor_updates": self.actor_updates}
        for name, module in (("critic", self.critic), ("target", self.target)):
            tensors.update(module_tensors(module, f"{name}/"))
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt)):
            opt_tensors, scalars[name] = optimizer_tensors(opt, f"{name}/")
            tensors.update(opt_tensors)
        tensors[GENERATOR] = self.generator.get_state()
        return snapshot(tensors), scalars

    def load_train_state(self, tensors: dict[str, torch.Tensor], scalars: dict) -> None:
        restore_module(self.critic, tensors, "critic/")
        restore_module(self.target, tensors, "target/")
        restore_optimizer(self.actor_opt, tensors, scalars["actor_opt"], "actor_opt/")
        restore_optimizer(self.critic_opt, tensors, scalars["critic_opt"], "critic_opt/")
        self.generator.set_state(tensors[GENERATOR])
        self.critic_updates = int(scalars["critic_updates"])
        self.actor_updates = int(scalars["actor_updates"])


__all__ = ["AWACLearner", "AWACUpdateConfig", "FeatureCache", "t1_agent", "transition_keys"]
