"""The off-policy AWAC learner: replay buffers in Redis -> critic and actor updates -> weights.

The real-robot setting of the paper (App. E). Transitions arrive through the inference
server's /transitions into `<replay>-online` (every chunk) and `<replay>-demo` (human
corrections); minibatches mix the two 50/50 when both hold data. The policy decodes with T = 1
from the stored x1, so a transition collected by any older policy, or by a human, is scored
under the current action-space distribution. Updates run at a fixed update-to-data ratio
(critic updates per online transition ingested), the critic warms up before the actor moves,
and every `publish_every` actor updates the weights go to the run's weight store, where the
server picks them up between batches.

A learner killed at any point and started again resumes from its newest checkpoint (agent,
critic, targets, optimisers, counters) and continues the weight versions after the newest in
the store; the transitions are in Redis and never depended on it.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from services.store import MixedSampler, ReplayBuffer, WeightStore
from structrl.agent import Agent, ExplorationSpec
from structrl.algos.awac import (
    AWACConfig,
    ChunkCritic,
    actor_loss,
    critic_losses,
    make_target,
    polyak_update,
    q_target,
)
from structrl.checkpoint import (
    checkpoint_name,
    find_latest,
    load_checkpoint,
    load_optimizer_state,
    load_train_state,
    mark_latest,
    optimizer_state_to_files,
)
from structrl.exploration import Sampled
from structrl.models.base import Observation

log = logging.getLogger("structrl.awac")


@dataclass(frozen=True)
class AWACLearnerConfig:
    checkpoint: str  # the SFT checkpoint to start from (decoded with T = 1)
    run_dir: str
    exploration: ExplorationSpec = field(default_factory=lambda: ExplorationSpec("structrl", 0.1))
    awac: AWACConfig = field(default_factory=AWACConfig)
    batch_size: int = 256
    demo_fraction: float = 0.5
    utd: float = 1.0  # critic updates per online transition ingested
    critic_warmup: int = 200  # critic updates before the first actor update
    publish_every: int = 25  # actor updates between published versions
    checkpoint_every: int = 500  # critic updates between checkpoints
    keep_versions: int | None = 20  # versions kept in the weight store; None: every one
    min_transitions: int = 32  # transitions (online + demo) before the first update
    actor_lr: float = 3e-5
    critic_lr: float = 3e-4
    grad_clip: float = 1.0
    critic_hidden: int = 256
    device: str = "auto"
    torch_threads: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.utd <= 0 or self.publish_every < 1 or self.checkpoint_every < 1:
            raise ValueError("batch_size, publish_every, checkpoint_every must be >= 1 and utd > 0")
        if self.keep_versions is not None and self.keep_versions < 1:
            raise ValueError(f"keep_versions must be >= 1 or None, got {self.keep_versions}")
        if self.critic_warmup < 0 or self.min_transitions < 1:
            raise ValueError("critic_warmup must be >= 0 and min_transitions >= 1")

    @property
    def checkpoint_dir(self) -> Path:
        return Path(self.run_dir) / "checkpoints"


def t1_agent(checkpoint: str, exploration: ExplorationSpec) -> Agent:
    """The checkpoint's policy decoded in one Euler step (the stored latent is then x1)."""
    ckpt = load_checkpoint(checkpoint)
    ckpt.policy = dataclasses.replace(ckpt.policy, denoise_steps=1)
    return Agent.from_checkpoint(ckpt, exploration)


class AWACLearner:
    """Critic and actor updates on numpy minibatches from the replay (the process-free part)."""

    def __init__(self, agent: Agent, cfg: AWACLearnerConfig, *, device: str = "cpu") -> None:
        if agent.model.config.use_rgb:
            raise ValueError("the AWAC learner reads state observations; this policy reads images")
        if agent.policy.denoise_steps != 1:
            raise ValueError(f"AWAC decodes with T = 1 from the stored x1, got T = {agent.policy.denoise_steps}")
        self.cfg = cfg
        self.device = torch.device(device)
        self.agent = agent.to(self.device)
        model = agent.model
        self.critic = ChunkCritic(model.context_dim, agent.stats.obs_dim, model.action_dim,
                                  hidden=cfg.critic_hidden).to(self.device)  # fmt: skip
        self.target = make_target(self.critic)
        actor_params = list(agent.model.parameters()) + list(agent.scheme.parameters())
        self.actor_opt = torch.optim.Adam(actor_params, lr=cfg.actor_lr, fused=True)  # as in PPOLearner
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=True)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.critic_updates = 0
        self.actor_updates = 0

    # -- batches ----------------------------------------------------------------------------
    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        stats = self.agent.stats
        t = lambda x, dtype=torch.float32: torch.as_tensor(x, dtype=dtype, device=self.device)  # noqa: E731
        latent = t(batch["latent"])
        # a transition without a latent (a human chunk sent on its own) gets a fresh x1
        missing = ~torch.as_tensor(batch["has_latent"], device=self.device)
        if missing.any():
            fresh = torch.randn(latent.shape, generator=self.generator).to(self.device)
            latent = torch.where(missing[:, None, None], fresh, latent)
        return {
            "state": t(stats.normalize_obs(batch["obs_state"])),
            "next_state": t(stats.normalize_obs(batch["next_obs_state"])),
            "action": t(stats.normalize_action(batch["action"])),  # executed chunk, policy space
            "rewards": t(batch["rewards"]),
            "steps": t(batch["steps"], torch.long),
            "terminal": t(batch["done"], torch.bool),
            "latent": latent,
        }

    def _features(self, state: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():  # cached observation features: the critic never trains the encoder
            return self.agent.model.pooled(self.agent.model.encode(Observation(state=state)))

    # -- updates ----------------------------------------------------------------------------
    def update(self, batch: dict[str, np.ndarray], *, actor: bool) -> dict[str, float]:
        """One critic update and, when `actor`, one actor update on the same minibatch."""
        b = self._tensors(batch)
        cfg = self.cfg.awac
        feat, feat_next = self._features(b["state"]), self._features(b["next_state"])
        with torch.no_grad():
            v_next = self.target.v(feat_next, b["next_state"])
            y = q_target(b["rewards"], b["steps"], b["terminal"], v_next, cfg.gamma)
            tq1, tq2 = self.target.q(feat, b["state"], b["action"])
            q_min = torch.minimum(tq1, tq2)
        q1, q2 = self.critic.q(feat, b["state"], b["action"])
        v = self.critic.v(feat, b["state"])
        terms = critic_losses(q1, q2, v, q_min, y, cfg)
        self.critic_opt.zero_grad(set_to_none=True)
        (terms.loss_q + terms.loss_v).backward()
        critic_norm = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.grad_clip)
        self.critic_opt.step()
        polyak_update(self.target, self.critic, cfg.tau_target)
        self.critic_updates += 1
        out = {"loss_q": terms.loss_q.detach().item(), "loss_v": terms.loss_v.detach().item(),
               "critic_grad_norm": float(critic_norm),
               **{k: float(v) for k, v in terms.diagnostics.items()}}  # fmt: skip
        if actor:
            out.update(self._actor_step(b, q_min - v.detach()))
        return out

    def _actor_step(self, b: dict[str, torch.Tensor], advantage: torch.Tensor) -> dict[str, float]:
        agent = self.agent
        ctx = agent.model.encode(Observation(state=b["state"]))
        n = b["action"].shape[0]
        zeros = torch.zeros(n, device=self.device)
        stored = Sampled(action=b["action"], clean=b["action"], latent=b["latent"],
                         latent_index=torch.zeros(n, dtype=torch.long, device=self.device), log_prob=zeros,
                         sigma=torch.zeros_like(b["action"]))  # fmt: skip
        ev = agent.scheme.evaluate(agent.model, ctx, stored)
        terms = actor_loss(ev.log_prob, advantage, self.cfg.awac)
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
        tensors: dict[str, torch.Tensor] = {}
        scalars: dict = {"critic_updates": self.critic_updates, "actor_updates": self.actor_updates}
        for name, module in (("critic", self.critic), ("target", self.target)):
            tensors.update({f"{name}/{k}": v.detach().cpu() for k, v in module.state_dict().items()})
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt)):
            t, s = optimizer_state_to_files(opt)
            tensors.update({f"{name}/{k}": v for k, v in t.items()})
            scalars[name] = s
        tensors["rng/generator"] = self.generator.get_state()
        # copies: the live optimiser state must not be shared with whoever loads this snapshot
        return {k: v.detach().clone() for k, v in tensors.items()}, scalars

    def load_train_state(self, tensors: dict[str, torch.Tensor], scalars: dict) -> None:
        def part(prefix: str) -> dict[str, torch.Tensor]:
            return {k.removeprefix(prefix): v for k, v in tensors.items() if k.startswith(prefix)}

        self.critic.load_state_dict(part("critic/"))
        self.target.load_state_dict(part("target/"))
        load_optimizer_state(self.actor_opt, part("actor_opt/"), scalars["actor_opt"])
        load_optimizer_state(self.critic_opt, part("critic_opt/"), scalars["critic_opt"])
        self.generator.set_state(tensors["rng/generator"])
        self.critic_updates = int(scalars["critic_updates"])
        self.actor_updates = int(scalars["actor_updates"])


class AWACService:
    """The learner process: replay -> updates at the configured UTD -> weight store, checkpoints."""

    def __init__(self, cfg: AWACLearnerConfig, *, client, run_id: str, replay: str, capacity: int) -> None:
        torch.set_num_threads(cfg.torch_threads)
        self.cfg = cfg
        device = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
        self.online = ReplayBuffer(client, f"{replay}-online", capacity=capacity)
        self.demo = ReplayBuffer(client, f"{replay}-demo", capacity=capacity)
        self.sampler = MixedSampler(self.online, self.demo, cfg.demo_fraction)
        self.weights = WeightStore(client, run_id)
        resume = find_latest(cfg.checkpoint_dir)
        agent = t1_agent(str(resume or cfg.checkpoint), cfg.exploration)
        self.learner = AWACLearner(agent, cfg, device=device)
        self.rng = np.random.default_rng(cfg.seed)
        self.resumed_from = str(resume) if resume else None
        if resume is not None:
            state = load_train_state(resume)
            if state is not None:
                self.learner.load_train_state(*state)
            self.rng = np.random.default_rng([cfg.seed, self.learner.critic_updates])
        latest = self.weights.latest_version()
        self.version = 0 if latest is None else latest
        if latest is None or resume is not None:
            self.publish()  # the server acts with exactly the learner's weights from the start
        self.last: dict[str, float] = {}

    def publish(self) -> int:
        agent = self.learner.agent
        self.version = self.weights.publish(agent.tensors(), config=agent.config_dict(), version=self.version + 1,
                                            keep=self.cfg.keep_versions)  # fmt: skip
        return self.version

    def due_updates(self) -> int:
        """Critic updates the update-to-data ratio allows now, beyond those already done."""
        if self.online.size() + self.demo.size() < self.cfg.min_transitions:
            return 0
        budget = int(self.cfg.utd * max(self.online.inserts(), self.cfg.min_transitions))
        return max(0, budget - self.learner.critic_updates)

    def step(self) -> dict[str, float]:
        """One critic (+ actor after warm-up) update; publishes and checkpoints on schedule."""
        learner = self.learner
        actor = learner.critic_updates >= self.cfg.critic_warmup
        batch = self.sampler.sample(self.cfg.batch_size, self.rng)
        self.last = learner.update(batch, actor=actor)
        if actor and learner.actor_updates % self.cfg.publish_every == 0:
            self.publish()
        if learner.critic_updates % self.cfg.checkpoint_every == 0:
            self.save()
        return self.last

    def save(self) -> str:
        learner = self.learner
        tensors, scalars = learner.train_state()
        path = learner.agent.save(
            self.cfg.checkpoint_dir / checkpoint_name(learner.critic_updates), step=learner.critic_updates,
            extra={"critic_updates": learner.critic_updates, "actor_updates": learner.actor_updates,
                   "version": self.version},
            train_tensors=tensors, train_scalars=scalars,
        )  # fmt: skip
        mark_latest(path)
        return str(path)

    def run(self, *, max_updates: int | None = None, idle_s: float = 0.05, should_stop=lambda: False) -> int:
        """Update whenever the UTD budget allows, until `max_updates` (this call) or `should_stop()`."""
        done = 0
        while (max_updates is None or done < max_updates) and not should_stop():
            if self.due_updates() == 0:
                time.sleep(idle_s)
                continue
            self.step()
            done += 1
        return done
