"""The PPO learner process: rollout queue -> `structrl.learners.ppo.PPOLearner` -> weight store.

`PPOLearnerService` is a plain class; `services.train` runs it as a Ray actor (on a GPU when one
is present). Each step pops `segments_per_update` fresh segments (`Segment.to_arrays()` as the
workers pushed them), updates, and publishes the new weights. On start it resumes from the
newest checkpoint in its run directory, drops segments left in the queue by a learner that is
gone, and publishes its own weights, numbering versions after the newest one in the weight
store (`services.learner.scaffold`). While Redis is unreachable it waits (`RedisRetry`): no
update is made until Redis is back, and a publish whose reply was lost is recognised on its retry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch

from services.learner.scaffold import LearnerScaffold, ScaffoldedService
from services.metrics import LearnerMetrics
from services.process import init_process
from services.store import RolloutBatch, RolloutQueue, connect
from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import load_task_checkpoint
from structrl.learners.ppo import PPOConfig, PPOLearner
from structrl.segment import Segment


@dataclass(frozen=True)
class PPOLearnerConfig:
    checkpoint: str  # the SFT checkpoint to start from
    run_dir: str  # checkpoints go to <run_dir>/checkpoints, where a restart resumes from
    task: str | None = None  # a multi-task checkpoint's task (default: its first)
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


class PPOLearnerService(ScaffoldedService):
    """Rollout queue -> PPO updates -> weight store, checkpoints on request (see the module docstring)."""

    def __init__(self, cfg: PPOLearnerConfig, *, redis_url: str, run_id: str) -> None:
        init_process(torch_threads=cfg.torch_threads)  # the Ray actor's process starts here
        self.cfg = cfg
        self.client = connect(redis_url)
        self.metrics = LearnerMetrics.create()
        # the first version is 0: workers start at -1 and take any published version
        self.scaffold = LearnerScaffold("learner", client=self.client, run_id=run_id, run_dir=cfg.run_dir,
                                        device=cfg.device, keep_versions=cfg.keep_versions, first_version=0,
                                        on_retry=self.metrics.redis_retries.inc)  # fmt: skip
        self.redis = self.scaffold.redis
        self.queue = RolloutQueue(self.client, run_id, max_staleness=cfg.max_staleness)
        start = load_task_checkpoint(self.scaffold.start_checkpoint(cfg.checkpoint), cfg.task)
        torch.manual_seed(cfg.seed)  # the heads an SFT checkpoint lacks (value, noise) start from the run's seed
        agent = Agent.from_checkpoint(start, cfg.exploration)
        self.learner = PPOLearner(agent, cfg.ppo, device=self.scaffold.device, seed=cfg.seed)
        extra = self.scaffold.restore(self.learner)
        self.env_steps = int(extra.get("env_steps", 0))
        self.iteration = int(extra.get("iteration", 0))
        self.weight_latencies: list[float] = []
        # segments waiting from before this learner (a restart, a reused run id) were collected
        # for a learner that is gone, maybe with other settings (segment length): not this one's
        self.redis(self.queue.clear)
        # workers act with exactly the learner's weights from the start, also where the store
        # holds versions this learner did not make (no checkpoint of them to resume from)
        self.publish()
        self.metrics_port = self.scaffold.serve_metrics(self.metrics.registry, port=cfg.metrics_port)

    @property
    def agent(self) -> Agent:
        return self.learner.agent

    def step(self, *, timeout: float = 600.0) -> dict:
        """Gather `segments_per_update` fresh segments, update, publish; returns statistics."""
        batches: list[RolloutBatch] = []
        start, outages = time.monotonic(), self.redis.waited_s
        while len(batches) < self.cfg.segments_per_update:
            # time spent waiting out a Redis outage does not count as waiting for rollouts
            if time.monotonic() - start - (self.redis.waited_s - outages) > timeout:
                raise TimeoutError(f"no rollouts for {timeout:.0f} s (have {len(batches)} segments)")
            need = self.cfg.segments_per_update - len(batches)
            pop = partial(self.queue.pop, current_version=self.version, max_items=need, timeout=1.0)
            batches.extend(self.redis(pop))
        # in worker order (each worker's in the order it pushed them), not in arrival order: with
        # lock-step collection the update is then a function of the workers' seeds alone
        batches.sort(key=lambda b: b.worker_id)
        segments = [Segment.from_arrays(b.arrays) for b in batches]
        versions = [b.version for b in batches]
        t0 = time.perf_counter()
        stats = self.learner.update(segments)
        dt = time.perf_counter() - t0
        self.publish()
        self.iteration += 1
        steps = sum(s.env_steps for s in segments)
        self.env_steps += steps
        self.weight_latencies.extend(x for s in segments for x in s.weight_latency)
        returns = np.concatenate([np.asarray(s.episodes.returns, np.float32) for s in segments])
        succ = np.concatenate([np.asarray(s.episodes.successes, bool) for s in segments])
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
        extra = {**(extra or {}), "env_steps": self.env_steps, "iteration": self.iteration, "version": self.version}
        return self.scaffold.save(self.agent, self.learner, step=self.iteration, extra=extra)

    def state(self) -> dict:
        lat = np.asarray(self.weight_latencies)
        return {"version": self.version, "iteration": self.iteration, "env_steps": self.env_steps,
                "resumed_from": self.resumed_from, "metrics_port": self.metrics_port,
                "weight_latency_p50": float(np.percentile(lat, 50)) if len(lat) else None,
                "weight_latency_p95": float(np.percentile(lat, 95)) if len(lat) else None,
                "weight_latency_count": len(lat)}  # fmt: skip


__all__ = ["PPOLearnerConfig", "PPOLearnerService"]
