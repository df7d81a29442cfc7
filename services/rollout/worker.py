"""A rollout worker process: ManiSkill env + the newest policy weights -> the rollout queue.

`RolloutWorker` is a plain class around `structrl.rollout.SegmentCollector`; `services.train`
runs it as a Ray actor (restarted by Ray when it dies). Each worker owns its env (one ManiSkill
CPU process per worker, or a GPU-vectorised env), pulls weights whenever a newer version is
published, and pushes each segment (`Segment.to_arrays()`) tagged with the version that
produced it. The env observes what the policy reads (`Agent.observe_in`): a VLA's cameras at its
image size in the rgb mode, whose frames and prompt go into each segment (the frames as Zstandard
files through the queue unless `rollout_images` says png or raw). While Redis is unreachable it waits
(`RedisRetry`) with the segment in hand and goes on when Redis is back.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from services.metrics import RolloutMetrics, serve
from services.process import init_process
from services.store import ImageCodec, RolloutQueue, RunRegistry, WeightStore, connect
from services.store.keys import run_key
from services.store.retry import RedisRetry
from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import load_task_checkpoint
from structrl.envs.maniskill import ChunkedEnv, EnvSpec
from structrl.rollout import SegmentCollector

LOCKSTEP_POLL_S = 0.02  # how often a lock-step worker that has pushed its share looks for new weights
ROLLOUT_IMAGES = ("zstd", "png", "raw")  # how a segment's frames travel through the rollout queue


def rollout_image_codec(rollout_images: str) -> ImageCodec | None:
    """The rollout queue's codec for `rollout_images` (None: raw); ValueError naming the choices."""
    if rollout_images not in ROLLOUT_IMAGES:
        raise ValueError(f"rollout_images must be one of {list(ROLLOUT_IMAGES)}, got {rollout_images!r}")
    return None if rollout_images == "raw" else ImageCodec(rollout_images)


@dataclass(frozen=True)
class WorkerConfig:
    checkpoint: str  # the SFT checkpoint the run starts from (architecture, normalisation)
    env: EnvSpec  # task, horizon, reward, backend; the observation is the policy's (Agent.observe_in)
    task: str | None = None  # a multi-task checkpoint's task (default: its first)
    rollout_images: str = "zstd"
    exploration: ExplorationSpec = field(default_factory=ExplorationSpec)
    segment_chunks: int = 32
    max_staleness: int = 1
    # lock step (services.train, collection "lockstep"): this many `collect_one` calls with each
    # weight version, then wait for the next one; None: collect without pause with the newest
    segments_per_version: int | None = None
    torch_threads: int = 1
    metrics_port: int | None = 0  # None: no metrics endpoint; 0: a free port

    def __post_init__(self) -> None:
        rollout_image_codec(self.rollout_images)  # validates
        if self.segments_per_version is not None and self.segments_per_version < 1:
            raise ValueError(f"segments_per_version must be >= 1 or None, got {self.segments_per_version}")


def restart_seed(seed: int, restarts: int) -> int:
    """The seed stream of a worker's start number `restarts` + 1: `seed` itself at its first start,
    then one drawn from (seed, restarts) by numpy's SeedSequence (63 bits), so that it meets no
    other worker's first stream (`train` numbers those run_seed * 1000 + index)."""
    if restarts == 0:
        return seed
    return int(np.random.SeedSequence([seed, restarts]).generate_state(1, np.uint64)[0] >> np.uint64(1))


class RolloutWorker:
    def __init__(self, cfg: WorkerConfig, *, redis_url: str, run_id: str, index: int, seed: int) -> None:
        init_process(torch_threads=cfg.torch_threads)  # the Ray actor's process starts here
        self.cfg = cfg
        self.run_id = run_id
        self.name = f"worker-{index}"
        self.client = connect(redis_url)
        self.weights = WeightStore(self.client, run_id)
        codec = rollout_image_codec(cfg.rollout_images)
        self.queue = RolloutQueue(self.client, run_id, max_staleness=cfg.max_staleness, image_codec=codec)
        self.registry = RunRegistry(self.client)
        self.metrics = RolloutMetrics.create(self.name)
        self.redis = RedisRetry(self.name, on_retry=self.metrics.redis_retries.inc)
        self.agent = Agent.from_checkpoint(load_task_checkpoint(cfg.checkpoint, cfg.task), cfg.exploration).eval()
        self.version = -1
        self._latencies: list[float] = []
        self.sync_weights()
        # a restarted worker gets a fresh seed stream: replaying the dead one's episodes would
        # duplicate data, so the restart count enters the seed
        restarts = self.redis(lambda: self.client.incr(run_key(run_id, "worker", index, "starts"))) - 1
        env = ChunkedEnv(self.agent.observe_in(cfg.env))
        self.collector = SegmentCollector(self.agent, env, worker_seed=restart_seed(seed, int(restarts)))
        self.metrics_port = None
        if cfg.metrics_port is not None:
            self.metrics_port = serve(self.metrics.registry, port=cfg.metrics_port)
            target = f"127.0.0.1:{self.metrics_port}"
            self.redis(lambda: self.client.hset(run_key(run_id, "metrics_targets"), self.name, target))

    def sync_weights(self) -> bool:
        latest = self.redis(self.weights.latest_version)
        if latest is None or latest <= self.version:
            return False
        version, tensors, config = self.redis(self.weights.load)  # the newest (retried if pruned under us)
        # over a frozen base: the frozen VLM stays the checkpoint's, and another base is refused
        self.agent.load_versioned(tensors, config, source=f"run {self.run_id!r} version {version}")
        if self.version >= 0:  # publish-to-rollout latency (publisher's and worker's wall clocks)
            self._latencies.append(time.time() - self.redis(lambda: self.weights.info(version)).created)
        self.version = version
        return True

    def collect_one(self) -> dict:
        """Collect and push one segment (one per sub-env) with the newest weights, or in lock step
        with the current version's; returns its summary."""
        if self.cfg.segments_per_version is None:
            self.sync_weights()
        t0 = time.perf_counter()
        segments = self.collector.collect_all(self.cfg.segment_chunks)  # one per sub-env
        dt = time.perf_counter() - t0
        m = self.metrics
        steps = episodes = 0
        for i, seg in enumerate(segments):
            if i == 0:  # the latencies measured since the last push travel once
                seg = dataclasses.replace(seg, weight_latency=tuple(self._latencies))
            arrays = seg.to_arrays()
            self.redis(lambda arrays=arrays: self.queue.push(arrays, version=self.version, worker_id=self.name))
            steps += seg.env_steps
            episodes += len(seg.episodes.returns)
            m.successes.inc(sum(seg.episodes.successes))
            m.segments.inc()
        self._latencies = []
        m.env_steps.inc(steps)
        m.episodes.inc(episodes)
        m.policy_version.set(self.version)
        m.steps_per_second.set(steps / dt)
        m.segment_seconds.observe(dt)
        return {"env_steps": steps, "seconds": dt, "version": self.version, "episodes": episodes,
                "segments": len(segments)}  # fmt: skip

    def run(self, max_segments: int | None = None) -> int:
        """Collect until the run is no longer 'running' (or max_segments); returns segments pushed.
        In lock step each version gets `segments_per_version` segments, then the worker polls the
        weight store until the learner publishes the next version (the one these segments make)."""
        share = self.cfg.segments_per_version
        pushed = with_version = 0
        while max_segments is None or pushed < max_segments:
            status = self.redis(lambda: self.registry.get(self.run_id)).get("status")
            if status not in ("created", "running"):
                break
            if share is not None and with_version >= share:
                if not self.sync_weights():
                    time.sleep(LOCKSTEP_POLL_S)
                    continue
                with_version = 0
            self.collect_one()
            pushed += 1
            with_version += 1
        return pushed

    def ping(self) -> dict:
        return {"name": self.name, "version": self.version, "metrics_port": self.metrics_port}
