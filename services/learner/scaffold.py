"""What a learner process needs beside its update step; the PPO and AWAC services share it.

- device: `structrl.device.resolve_device` ("auto": the GPU when torch sees one)
- resume: the newest checkpoint in `<run_dir>/checkpoints` (its `latest` pointer) is where the
  agent starts and where the learner's train state comes from; without one the run starts
  from the given checkpoint
- save: a checkpoint with the learner's train state, then `latest` pointed at it
- publish: the agent's weights as the next version of the run's weight store; versions continue
  after the newest one in the store, so a restarted learner neither repeats nor reuses one; a
  VLA with a frozen VLM publishes its trainable share over the frozen base's identity
  (`structrl.frozen_base`)
- metrics: the process's Prometheus registry served on a port, its address recorded in the
  run's `metrics_targets` hash under the learner's name
- one Redis-outage policy: every Redis operation goes through one `RedisRetry`, which waits
  out an outage and tries the same operation again. A publish is idempotent (the learner is
  the run's one publisher, and its weights do not change between attempts), so a retry after
  a commit whose reply was lost with the connection finds that commit instead of failing.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import redis
import torch

from services.metrics import serve
from services.store import WeightStore
from services.store.keys import run_key
from services.store.retry import RedisRetry
from structrl.agent import Agent
from structrl.checkpoint import find_latest, load_checkpoint, load_train_state
from structrl.device import resolve_device
from structrl.train_state import save_as_latest


class Resumable(Protocol):
    def train_state(self) -> tuple[dict[str, torch.Tensor], dict]: ...

    def load_train_state(self, tensors: dict[str, torch.Tensor], scalars: dict) -> None: ...


class LearnerScaffold:
    """Device, resume, checkpoints, publishing and metrics of one learner process (see the module
    docstring). `name` labels its Redis retries and its metrics target."""

    def __init__(
        self,
        name: str,
        *,
        client: redis.Redis,
        run_id: str,
        run_dir: str | Path,
        device: str = "auto",
        keep_versions: int | None = None,
        first_version: int = 1,
        on_retry: Callable[[], None] | None = None,
    ) -> None:
        self.name = name
        self.client = client
        self.run_id = run_id
        self.device = resolve_device(device)
        self.checkpoint_dir = Path(run_dir) / "checkpoints"
        self.keep_versions = keep_versions
        self.redis = RedisRetry(name, on_retry=on_retry)
        self.weights = WeightStore(client, run_id)
        self.resume = find_latest(self.checkpoint_dir)
        latest = self.redis(self.weights.latest_version)
        # the version last published; the next publish is version + 1 (first_version in an empty store)
        self.version = first_version - 1 if latest is None else latest
        self.metrics_port: int | None = None

    @property
    def resumed_from(self) -> str | None:
        return str(self.resume) if self.resume is not None else None

    def start_checkpoint(self, checkpoint: str) -> str:
        """Where the agent starts: the run's newest checkpoint, else `checkpoint`."""
        return str(self.resume) if self.resume is not None else checkpoint

    def restore(self, learner: Resumable) -> dict:
        """Load the newest checkpoint's train state into `learner`; returns that checkpoint's
        `extra` (counters the service saved), {} when the run starts fresh."""
        if self.resume is None:
            return {}
        state = load_train_state(self.resume)
        if state is not None:
            learner.load_train_state(*state)
        return load_checkpoint(self.resume).extra

    def save(self, agent: Agent, learner: Resumable, *, step: int, extra: dict) -> str:
        """A checkpoint of the agent and the learner's train state at `step`, marked latest."""
        tensors, scalars = learner.train_state()
        write = partial(agent.save, step=step, extra=extra, train_tensors=tensors, train_scalars=scalars)
        return str(save_as_latest(self.checkpoint_dir, step, write))

    def publish(self, agent: Agent) -> int:
        """Publish the agent's weights as the next version, idempotently, through the retry: every
        tensor, or with a frozen VLM the trainable share and the frozen part's identity
        (`Agent.versioned`); readers keep the frozen part of the checkpoint they started from."""
        tensors, config = agent.versioned()
        publish = partial(self.weights.publish, tensors, config=config, version=self.version + 1,
                          keep=self.keep_versions, idempotent=True)  # fmt: skip
        self.version = self.redis(publish)
        return self.version

    def serve_metrics(self, registry, *, port: int | None) -> int | None:
        """Serve `registry` on `port` (0: a free one; None: not at all) and record its address
        in the run's `metrics_targets` (the trainer writes Prometheus' file_sd targets from it)."""
        if port is None:
            return None
        self.metrics_port = serve(registry, port=port)
        target = f"127.0.0.1:{self.metrics_port}"
        self.redis(lambda: self.client.hset(run_key(self.run_id, "metrics_targets"), self.name, target))
        return self.metrics_port


__all__ = ["LearnerScaffold", "Resumable"]


class ScaffoldedService:
    """What a learner service shows of its scaffold: its version, where it resumed from, and
    publishing its learner's agent. Subclasses set `scaffold` and `learner` (with an `agent`)."""

    scaffold: LearnerScaffold
    learner: Any

    @property
    def version(self) -> int:
        return self.scaffold.version

    @property
    def resumed_from(self) -> str | None:
        return self.scaffold.resumed_from

    def publish(self) -> int:
        return self.scaffold.publish(self.learner.agent)
