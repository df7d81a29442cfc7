"""The off-policy AWAC learner process: replay buffers in Redis -> `structrl.learners.awac` -> weights.

The real-robot setting of the paper (App. E). Transitions arrive through the inference
server's /transitions into `<replay>-online` (every chunk) and `<replay>-demo` (human
corrections); minibatches mix the two 50/50 when both hold data. The policy decodes with T = 1
from the stored x1, so a transition collected by any older policy, or by a human, is scored
under the current action-space distribution. Updates run at a fixed update-to-data ratio
(critic updates per online transition ingested), the critic warms up before the actor moves,
and every `publish_every` actor updates the weights go to the run's weight store, where the
server picks them up between batches. The update-to-data ratio is a rate limiter in Reverb's
sense (`services.store.rate_limit`): at most utd x batch_size rows drawn per online transition
inserted, nothing before `min_transitions` are stored; its state is in the metrics.

A learner killed at any point and started again resumes from its newest checkpoint (agent,
critic, targets, optimisers, counters), publishes its weights and continues the versions after
the newest in the store (`services.learner.scaffold`); the transitions are in Redis and never
depended on it. While Redis is unreachable every Redis operation waits (`RedisRetry`) and the
learner goes on where it was when Redis is back; a publish whose reply was lost is recognised
on its retry.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import redis
import torch

from services.learner.scaffold import LearnerScaffold, ScaffoldedService
from services.metrics import AWAC_GAUGES, AWACMetrics
from services.presets import DEFAULT_METHOD, checkpoint_exploration
from services.store import MixedSampler, ReplayBuffer
from services.store.memory import redis_memory
from services.store.rate_limit import RateLimit, RateLimiter, RateState
from services.store.replay import PrefetchSampler
from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import Checkpoint, load_task_checkpoint
from structrl.learners.awac import AWACLearner, AWACUpdateConfig

log = logging.getLogger("structrl.awac")


@dataclass(frozen=True)
class AWACLearnerConfig:
    checkpoint: str  # the SFT checkpoint to start from (decoded with T = 1)
    run_dir: str  # checkpoints go to <run_dir>/checkpoints, where a restart resumes from
    task: str | None = None  # a multi-task checkpoint's task to adapt, with its statistics (default: its first)
    method: str = DEFAULT_METHOD  # an action-space method
    # its base noise level; None: the start checkpoint's own for that method (a resumed run's),
    # else `services.presets.default_sigma` of the task's action statistics (`awac_exploration`)
    sigma: float | None = None
    awac: AWACUpdateConfig = field(default_factory=AWACUpdateConfig)
    batch_size: int = 256
    demo_fraction: float = 0.5
    utd: float = 1.0  # critic updates per online transition ingested (the rate limiter's bound)
    critic_warmup: int = 200  # critic updates before the first actor update
    publish_every: int = 25  # actor updates between published versions
    checkpoint_every: int = 500  # critic updates between checkpoints
    keep_versions: int | None = 20  # versions kept in the weight store; None: every one
    min_transitions: int = 32  # transitions (online + demo) before the first update
    memory_every_s: float = 5.0  # how often the replay and Redis memory gauges are read
    # draw the next minibatch on a background thread during each update (PrefetchSampler): the
    # same rows, each drawn one update earlier; for image buffers, whose draws are decode-bound
    prefetch: bool = False
    device: str = "auto"
    seed: int = 0
    metrics_port: int | None = 0  # 0: a free port; None: no metrics endpoint

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.utd <= 0 or self.publish_every < 1 or self.checkpoint_every < 1:
            raise ValueError("batch_size, publish_every, checkpoint_every must be >= 1 and utd > 0")
        if self.keep_versions is not None and self.keep_versions < 1:
            raise ValueError(f"keep_versions must be >= 1 or None, got {self.keep_versions}")
        if self.critic_warmup < 0 or self.min_transitions < 1:
            raise ValueError("critic_warmup must be >= 0 and min_transitions >= 1")
        if self.sigma is not None and not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")


def awac_exploration(ckpt: Checkpoint, method: str, sigma: float | None) -> ExplorationSpec:
    """The exploration AWAC adapts `ckpt` (one task's policy) with: `checkpoint_exploration`'s,
    without a number of denoising steps (AWAC decodes with T = 1 from the stored x1)."""
    exploration = checkpoint_exploration(ckpt, method, sigma)
    return dataclasses.replace(exploration, denoise_steps=None)


def t1_task_agent(ckpt: Checkpoint, exploration: ExplorationSpec) -> Agent:
    """`ckpt`'s policy decoded in one Euler step (the stored latent is then x1), as
    `structrl.learners.awac.t1_agent` builds it from a path."""
    return Agent.from_checkpoint(dataclasses.replace(ckpt, policy=dataclasses.replace(ckpt.policy, denoise_steps=1)),
                                 exploration)  # fmt: skip


class AWACService(ScaffoldedService):
    """Replay -> updates at the configured UTD -> weight store, checkpoints (see the module docstring)."""

    def __init__(self, cfg: AWACLearnerConfig, *, client: redis.Redis, run_id: str, replay: str, capacity: int) -> None:
        self.cfg = cfg
        self.metrics = AWACMetrics.create()
        self.scaffold = LearnerScaffold("awac-learner", client=client, run_id=run_id, run_dir=cfg.run_dir,
                                        device=cfg.device, keep_versions=cfg.keep_versions, first_version=1,
                                        on_retry=self.metrics.redis_retries.inc)  # fmt: skip
        self.redis = self.scaffold.redis
        self.online = ReplayBuffer(client, f"{replay}-online", capacity=capacity)
        self.demo = ReplayBuffer(client, f"{replay}-demo", capacity=capacity)
        self.sampler = MixedSampler(self.online, self.demo, cfg.demo_fraction)
        self.limiter = RateLimiter(RateLimit(cfg.min_transitions, cfg.utd * cfg.batch_size), batch=cfg.batch_size)
        self._inserts: tuple[int, int] | None = None  # (online, demo) counters as last read
        self._memory_read_at = -float("inf")
        # a task the checkpoint was not trained on fails here, before anything is written
        start = load_task_checkpoint(self.scaffold.start_checkpoint(cfg.checkpoint), cfg.task)
        torch.manual_seed(cfg.seed)  # the fresh critic and heads start from the run's seed, as in PPO
        agent = t1_task_agent(start, awac_exploration(start, cfg.method, cfg.sigma))
        self.learner = AWACLearner(agent, cfg.awac, device=self.scaffold.device, seed=cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.scaffold.restore(self.learner)
        if self.scaffold.resume is not None:  # a fresh stream: not the rows the first run drew
            self.rng = np.random.default_rng([cfg.seed, self.learner.critic_updates])
        self.prefetch = PrefetchSampler(self.sampler, cfg.batch_size, self.rng) if cfg.prefetch else None
        # the server acts with exactly the learner's weights from the start, also where the store
        # holds versions this learner did not make (no checkpoint of them to resume from)
        self.publish()
        self.metrics_port = self.scaffold.serve_metrics(self.metrics.registry, port=cfg.metrics_port)
        self.last: dict[str, float] = {}

    def replay_sizes(self) -> dict[str, int]:
        """Transitions stored now in the online and demo buffers."""
        online, demo = self.redis(self.sampler.inserts)
        return {"online": min(online, self.online.capacity), "demo": min(demo, self.demo.capacity)}

    def rate_state(self, inserts: tuple[int, int] | None = None) -> RateState:
        """The rate limiter's state for the (online, demo) counters `inserts`, read now when None."""
        online, demo = self.redis(self.sampler.inserts) if inserts is None else inserts
        self._inserts = (online, demo)
        stored = min(online, self.online.capacity) + min(demo, self.demo.capacity)
        samples = self.learner.critic_updates * self.cfg.batch_size
        return self.limiter.state(stored=stored, inserts=online, samples=samples)

    def due_updates(self) -> int:
        """Critic updates the rate limiter (the update-to-data ratio) allows now, beyond those already done."""
        return self.rate_state().due

    def _sample(self) -> dict[str, np.ndarray]:
        """A minibatch; a draw retried after an outage repeats the same rows."""
        start = self.rng.bit_generator.state

        def draw():
            self.rng.bit_generator.state = start
            return self.sampler.draw(self.cfg.batch_size, self.rng)

        t0 = time.perf_counter()  # with prefetching: how long the update waited for its rows
        got = self.redis(draw if self.prefetch is None else self.prefetch.draw)
        self.metrics.sample_seconds.observe(time.perf_counter() - t0)
        self._inserts = got.inserts
        return got.batch

    def step(self) -> dict[str, float]:
        """One critic (+ actor after warm-up) update; publishes and checkpoints on schedule."""
        learner = self.learner
        t0 = time.perf_counter()
        actor = learner.critic_updates >= self.cfg.critic_warmup
        self.last = learner.update(self._sample(), actor=actor)
        if actor and learner.actor_updates % self.cfg.publish_every == 0:
            self.publish()
        if learner.critic_updates % self.cfg.checkpoint_every == 0:
            self.save()
        m = self.metrics
        m.update_seconds.observe(time.perf_counter() - t0)
        m.critic_updates.inc()
        if "loss_actor" in self.last:
            m.actor_updates.inc()
        for k in AWAC_GAUGES:
            if k in self.last:
                m.stats[k].set(self.last[k])
        self.record()
        return self.last

    def record(self, state: RateState | None = None) -> None:
        """The version, replay and rate-limiter gauges, as last read (the counters of the last draw
        or limiter check); the memory gauges every `memory_every_s`."""
        m = self.metrics
        m.policy_version.set(self.version)
        state = state or self.rate_state(self._inserts)
        for name, buf, inserts in (("online", self.online, state.inserts), ("demo", self.demo, self._inserts[1])):
            m.replay_size.labels(name).set(min(inserts, buf.capacity))
            m.replay_inserts.labels(name).set(inserts)
            m.replay_capacity.labels(name).set(buf.capacity)
            m.replay_evicted.labels(name).set(max(0, inserts - buf.capacity))
        for reason in ("min_size", "ratio"):
            m.rate_limited.labels(reason).set(float(state.reason == reason))
        m.samples.set(state.samples)
        m.samples_per_insert.set(state.samples_per_insert)
        m.max_samples_per_insert.set(self.limiter.limit.samples_per_insert)
        m.min_size.set(self.limiter.limit.min_size)
        cache = self.learner.feature_cache  # None (all zeros) unless a frozen VLA's features are cached
        m.feature_cache_bytes.set(cache.nbytes if cache else 0)
        m.feature_cache_hits.labels("hit").set(cache.hits if cache else 0)
        m.feature_cache_hits.labels("miss").set(cache.misses if cache else 0)
        if time.monotonic() - self._memory_read_at >= self.cfg.memory_every_s:
            self._memory_read_at = time.monotonic()
            for name, buf in (("online", self.online), ("demo", self.demo)):
                mem = self.redis(buf.memory)
                m.replay_bytes.labels(name).set(mem.bytes_used)
                m.replay_capacity_bytes.labels(name).set(mem.bytes_at_capacity)
            server = self.redis(lambda: redis_memory(self.scaffold.client))
            m.redis_used_bytes.set(server.used_bytes)
            m.redis_max_bytes.set(server.max_bytes)
            m.redis_oom_refusals.set(server.oom_refusals)

    def save(self) -> str:
        learner = self.learner
        extra = {"critic_updates": learner.critic_updates, "actor_updates": learner.actor_updates,
                 "version": self.version}  # fmt: skip
        return self.scaffold.save(learner.agent, learner, step=learner.critic_updates, extra=extra)

    def run(
        self,
        *,
        max_updates: int | None = None,
        idle_s: float = 0.05,
        should_stop: Callable[[], bool] = lambda: False,
        log_every: int | None = None,
    ) -> int:
        """Update whenever the UTD budget allows, until `max_updates` (this call) or `should_stop()`;
        returns the updates made. Logs a line every `log_every` updates."""
        done = 0
        while (max_updates is None or done < max_updates) and not should_stop():
            # the counters of the last draw first: they only grow, so a budget they allow is allowed
            state = self.rate_state(self._inserts)
            if state.blocked:
                state = self.rate_state()
            if state.blocked:
                t0 = time.monotonic()
                self.record(state)
                time.sleep(idle_s)
                self.metrics.rate_limited_seconds.inc(time.monotonic() - t0)
                continue
            stats = self.step()
            done += 1
            if log_every and done % log_every == 0:
                sizes = self.replay_sizes()
                log.info("updates %d (actor %d) | version %d | online %d demo %d | loss_q %.4f loss_v %.4f | w %.2f",
                         self.learner.critic_updates, self.learner.actor_updates, self.version, sizes["online"],
                         sizes["demo"], stats["loss_q"], stats["loss_v"],
                         stats.get("weight_mean", float("nan")))  # fmt: skip
        return done


__all__ = ["AWACLearnerConfig", "AWACService", "awac_exploration", "t1_task_agent"]
