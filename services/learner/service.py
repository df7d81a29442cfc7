"""The learner process: consume segments, update with PPO, publish weights, checkpoint.

`LearnerService` is a plain class; `services.train` runs it as a Ray actor (on a GPU when one
is present). On start it resumes from the newest checkpoint in its run directory, and continues
numbering versions after the newest one in the weight store, so a restarted learner neither
repeats nor reuses a version. While Redis is unreachable it waits (`RedisRetry`): no update is
made until Redis is back, and a publish whose reply was lost is recognised on its retry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from services.learner.ppo import PPOConfig, PPOLearner
from services.metrics import LearnerMetrics, serve
from services.store import RolloutQueue, WeightStore, connect
from services.store.keys import run_key
from services.store.retry import RedisRetry
from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import checkpoint_name, find_latest, load_checkpoint, load_train_state, mark_latest


@dataclass(frozen=True)
class LearnerConfig:
    checkpoint: str  # the SFT checkpoint to start from
    run_dir: str
    exploration: ExplorationSpec = field(default_factory=ExplorationSpec)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    segments_per_update: int = 4
    max_staleness: int = 1
    # versions kept in the weight store (older ones are deleted after each publish, except pinned
    # ones: queued evaluations); None keeps every version (3.4 MB each for the default model)
    keep_versions: int | None = 50
    device: str = "auto"
    torch_threads: int = 1
    seed: int = 0
    metrics_port: int | None = 0

    @property
    def checkpoint_dir(self) -> Path:
        return Path(self.run_dir) / "checkpoints"


class LearnerService:
    def __init__(self, cfg: LearnerConfig, *, redis_url: str, run_id: str) -> None:
        torch.set_num_threads(cfg.torch_threads)
        self.cfg = cfg
        device = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
        self.client = connect(redis_url)
        self.weights = WeightStore(self.client, run_id)
        self.queue = RolloutQueue(self.client, run_id, max_staleness=cfg.max_staleness)
        resume = find_latest(cfg.checkpoint_dir)
        agent = Agent.from_checkpoint(resume or cfg.checkpoint, cfg.exploration)
        self.learner = PPOLearner(agent, cfg.ppo, device=device, seed=cfg.seed)
        self.metrics = LearnerMetrics.create()
        self.redis = RedisRetry("learner", on_retry=self.metrics.redis_retries.inc)
        self.env_steps = 0
        self.iteration = 0
        self.weight_latencies: list[float] = []
        if resume is not None:
            state = load_train_state(resume)
            if state is not None:
                self.learner.load_train_state(*state)
            extra = load_checkpoint(resume).extra
            self.env_steps = int(extra.get("env_steps", 0))
            self.iteration = int(extra.get("iteration", 0))
        # segments waiting from before this learner (a restart, a reused run id) were collected
        # for a learner that is gone, maybe with other settings (segment length): not this one's
        self.redis(self.queue.clear)
        latest = self.redis(self.weights.latest_version)
        self.version = -1 if latest is None else latest
        self.resumed_from = str(resume) if resume else None
        # workers act with exactly the learner's weights from the start, also where the store
        # holds versions this learner did not make (no checkpoint of them to resume from)
        self.publish()
        self.metrics_port = (
            serve(self.metrics.registry, port=cfg.metrics_port) if cfg.metrics_port is not None else None
        )
        if self.metrics_port is not None:
            target = f"127.0.0.1:{self.metrics_port}"
            self.redis(lambda: self.client.hset(run_key(run_id, "metrics_targets"), "learner", target))

    @property
    def agent(self) -> Agent:
        return self.learner.agent

    def publish(self) -> int:
        # idempotent: a retry after a lost reply finds its own commit (the learner is the run's
        # one publisher, and nothing changes the weights between attempts)
        publish = partial(self.weights.publish, self.agent.tensors(), config=self.agent.config_dict(),
                          version=self.version + 1, keep=self.cfg.keep_versions, idempotent=True)  # fmt: skip
        self.version = self.redis(publish)
        return self.version

    def step(self, *, timeout: float = 600.0) -> dict:
        """Gather `segments_per_update` fresh segments, update, publish; returns statistics."""
        segments, versions = [], []
        start, outages = time.monotonic(), self.redis.waited_s
        while len(segments) < self.cfg.segments_per_update:
            # time spent waiting out a Redis outage does not count as waiting for rollouts
            if time.monotonic() - start - (self.redis.waited_s - outages) > timeout:
                raise TimeoutError(f"no rollouts for {timeout:.0f} s (have {len(segments)} segments)")
            need = self.cfg.segments_per_update - len(segments)
            pop = partial(self.queue.pop, current_version=self.version, max_items=need, timeout=1.0)
            for b in self.redis(pop):
                segments.append(b.arrays)
                versions.append(b.version)
        t0 = time.perf_counter()
        stats = self.learner.update(segments)
        dt = time.perf_counter() - t0
        self.publish()
        self.iteration += 1
        steps = int(sum(int(s["env_steps"]) for s in segments))
        self.env_steps += steps
        self.weight_latencies.extend(float(x) for s in segments for x in s.get("weight_latency", ()))
        returns = np.concatenate([s["ep_return"] for s in segments])
        succ = np.concatenate([s["ep_success"] for s in segments])
        stats.update(
            iteration=self.iteration, version=self.version, env_steps=self.env_steps, batch_env_steps=steps,
            update_seconds=dt, staleness=float(np.mean([self.version - 1 - v for v in versions])),
            episodes=len(succ), success_rate=float(succ.mean()) if len(succ) else float("nan"),
            episode_return=float(returns.mean()) if len(returns) else float("nan"),
            queue_depth=self.redis(self.queue.depth), stale_dropped=self.redis(self.queue.dropped_stale),
        )  # fmt: skip
        self._record(stats, steps, dt)
        return stats

    def _record(self, stats: dict, steps: int, dt: float) -> None:
        m = self.metrics
        m.updates.inc()
        m.policy_version.set(self.version)
        m.queue_depth.set(stats["queue_depth"])
        m.stale_dropped.set(stats["stale_dropped"])
        m.staleness.set(stats["staleness"])
        m.update_seconds.observe(dt)
        m.env_steps.inc(steps)
        if stats["episodes"]:
            m.success_rate.set(stats["success_rate"])
        for k, g in m.stats.items():
            if k in stats:
                g.set(stats[k])

    def record_eval(self, success: float) -> None:
        self.metrics.eval_success.set(success)

    def save(self, extra: dict | None = None) -> str:
        tensors, scalars = self.learner.train_state()
        path = self.agent.save(
            self.cfg.checkpoint_dir / checkpoint_name(self.iteration), step=self.iteration,
            extra={**(extra or {}), "env_steps": self.env_steps, "iteration": self.iteration, "version": self.version},
            train_tensors=tensors, train_scalars=scalars,
        )  # fmt: skip
        mark_latest(path)
        return str(path)

    def state(self) -> dict:
        lat = np.asarray(self.weight_latencies)
        return {"version": self.version, "iteration": self.iteration, "env_steps": self.env_steps,
                "resumed_from": self.resumed_from, "metrics_port": self.metrics_port,
                "weight_latency_p50": float(np.percentile(lat, 50)) if len(lat) else None,
                "weight_latency_p95": float(np.percentile(lat, 95)) if len(lat) else None,
                "weight_latency_count": len(lat)}  # fmt: skip
