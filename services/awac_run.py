"""`structrl awac`: the off-policy AWAC learner process for a robot (or `structrl robot-sim`).

Reads the replay buffers the inference server writes (`<replay>-online`, `<replay>-demo`),
updates at the configured update-to-data ratio and publishes weights to the run's weight store,
which `structrl serve --run RUN` follows. It needs the same Redis as the server ($REDIS_URL or
--redis-url). SIGTERM or SIGINT (Ctrl-C) ends it after the update in progress: it checkpoints,
prints its summary and exits with status 0 (a second signal stops at once). A learner killed
outright resumes from its newest checkpoint when started again with the same --run and --out-dir.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, fields
from pathlib import Path

from services.learner.awac import AWACLearnerConfig, AWACService
from services.process import init_process, stop_on_signals
from services.store import connect
from services.store.keys import check_name
from structrl.algos.awac import AWACConfig
from structrl.checkpoint import is_checkpoint, load_checkpoint
from structrl.learners.awac import AWACUpdateConfig, CriticPrecision

log = logging.getLogger("structrl.awac")


@dataclass(frozen=True, kw_only=True)
class AWACOptions:
    """How the AWAC learner learns: exploration, update schedule, optimisers, process settings.

    Declared once for `structrl awac` (AWACRunConfig derives from it) and `structrl stack up`
    (which nests it and starts the learner with `to_argv()`); where the learner's own configs
    have a default, it is theirs.
    """

    method: str = AWACLearnerConfig.method  # an action-space method (`structrl.exploration.action_space_methods()`)
    # The base noise level; None: the start checkpoint's own for --method (a resumed run keeps its
    # level), else `services.presets.default_sigma` of its action statistics (0.2 z-scored, 0.05 in
    # controller units), as train, eval and serve. It was 0.1: set with the first learner, when
    # actions were in controller units and train's default was 0.05, with no run or note behind
    # it; the AWAC figures in docs/RESULTS.md pass --sigma 0.1 themselves (bench/awac_learning.py).
    sigma: float | None = AWACLearnerConfig.sigma
    replay_capacity: int = 200_000
    utd: float = AWACLearnerConfig.utd  # critic updates per online transition ingested
    batch_size: int = AWACLearnerConfig.batch_size
    critic_warmup: int = AWACLearnerConfig.critic_warmup  # critic updates before the first actor update
    min_transitions: int = AWACLearnerConfig.min_transitions  # transitions stored before the first update
    publish_every: int = AWACLearnerConfig.publish_every  # actor updates between published weight versions
    checkpoint_every: int = AWACLearnerConfig.checkpoint_every  # critic updates between checkpoints
    keep_versions: int | None = AWACLearnerConfig.keep_versions  # weight versions kept in Redis; None: every one
    actor_lr: float = AWACUpdateConfig.actor_lr
    critic_lr: float = AWACUpdateConfig.critic_lr
    # a frozen VLA's pooled features of drawn transitions kept in the learner's memory (0: none)
    feature_cache_bytes: int = AWACUpdateConfig.feature_cache_bytes
    # the critic's matrix products in bfloat16 (weights, losses and the actor stay float32): 1.86x
    # the critic updates/s on an AMD Zen 5, 0.74x on an Intel Xeon without AMX, where the learner
    # warns (docs/RESULTS.md, "Replay")
    critic_precision: CriticPrecision = AWACUpdateConfig.critic_precision
    gamma: float = AWACConfig.gamma
    device: str = AWACLearnerConfig.device
    # draw the next minibatch during each update (same rows, one update earlier): for image replays
    prefetch: bool = AWACLearnerConfig.prefetch
    torch_threads: int = 1
    seed: int = AWACLearnerConfig.seed
    log_every: int = 50

    def __post_init__(self) -> None:
        from structrl.exploration import action_space_methods

        if self.method not in action_space_methods():
            known = ", ".join(action_space_methods())
            raise ValueError(f"--method must be an action-space method ({known}), got {self.method!r}")
        if self.sigma is not None and not self.sigma > 0:
            raise ValueError(f"--sigma must be > 0, got {self.sigma}")

    def to_argv(self) -> list[str]:
        """These options as `structrl awac` flags, the ones set away from their defaults (for the
        rest the learner's defaults are these same ones)."""
        argv: list[str] = []
        for f in fields(AWACOptions):
            value = getattr(self, f.name)
            if value == f.default:
                continue
            flag = "--" + f.name.replace("_", "-")
            if isinstance(value, bool):
                argv.append(flag if value else "--no-" + flag.removeprefix("--"))
            else:
                argv += [flag, str(value)]  # str(None) == "None", which tyro reads back as None
        return argv


@dataclass(frozen=True, kw_only=True)
class AWACRunConfig(AWACOptions):
    """Off-policy AWAC on a robot's transitions (Redis replay), publishing weights for `structrl serve --run`."""

    checkpoint: str  # SFT checkpoint to adapt (decoded with T = 1)
    # A multi-task checkpoint's task to adapt, with its statistics (default: its first). The
    # published versions are that task's policy: serve them with `serve --run RUN`, or
    # `serve --checkpoint CKPT --task TASK --run RUN` (a VLA over a frozen base needs --checkpoint).
    task: str | None = None
    run: str = "awac"
    replay: str | None = None  # replay buffer prefix; default: the run id (as `structrl serve --run`)
    max_updates: int | None = None
    duration_s: float | None = None
    out_dir: str = "runs/awac"
    redis_url: str | None = None  # default: $REDIS_URL (the server's Redis)
    metrics_port: int | None = 0  # 0: a free port; None: no metrics endpoint

    def __post_init__(self) -> None:
        super().__post_init__()
        check_name("--run", self.run)
        if self.replay is not None:
            check_name("--replay", self.replay)
        if not is_checkpoint(self.checkpoint):
            raise ValueError(f"checkpoint not found: {self.checkpoint}")
        if self.task is not None:  # one the checkpoint was not trained on: refused before Redis is reached
            load_checkpoint(self.checkpoint, tensors=False).for_task(self.task)

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.run


def run_awac(cmd: AWACRunConfig) -> dict:
    """Learn until max_updates, duration_s or a stop signal, checkpoint, print and return the summary
    (after a signal, `Stopped` is raised once the summary is out)."""
    with stop_on_signals() as stop:
        service = _start(cmd)
        t0 = time.monotonic()

        def done() -> bool:
            return stop.requested or (cmd.duration_s is not None and time.monotonic() - t0 > cmd.duration_s)

        with stop.deferred():  # a signal ends the loop between updates, and the checkpoint is still written
            service.run(max_updates=cmd.max_updates, should_stop=done, log_every=cmd.log_every)
            path = service.save()  # the checkpoint is local: it does not need Redis
        sizes = service.replay_sizes()
        summary = {"run": cmd.run, "critic_updates": service.learner.critic_updates,
                   "actor_updates": service.learner.actor_updates, "version": service.version, "checkpoint": path,
                   "online": sizes["online"], "demo": sizes["demo"]}  # fmt: skip
        print(json.dumps(summary), flush=True)
        stop.check()
    return summary


def _start(cmd: AWACRunConfig) -> AWACService:
    """The learner service on the server's Redis, its metrics endpoint written as a Prometheus target."""
    init_process(torch_threads=cmd.torch_threads)
    logging.basicConfig(level="INFO", format="%(asctime)s %(name)s %(levelname)s %(message)s")
    url = cmd.redis_url or os.environ.get("REDIS_URL")
    if not url:
        raise ValueError("the AWAC learner reads the inference server's Redis: give --redis-url or set REDIS_URL")
    cfg = AWACLearnerConfig(
        checkpoint=cmd.checkpoint, run_dir=str(cmd.run_dir), task=cmd.task, method=cmd.method, sigma=cmd.sigma,
        awac=AWACUpdateConfig(loss=AWACConfig(gamma=cmd.gamma), actor_lr=cmd.actor_lr, critic_lr=cmd.critic_lr,
                              feature_cache_bytes=cmd.feature_cache_bytes, critic_precision=cmd.critic_precision),
        batch_size=cmd.batch_size, utd=cmd.utd, critic_warmup=cmd.critic_warmup, min_transitions=cmd.min_transitions,
        publish_every=cmd.publish_every, checkpoint_every=cmd.checkpoint_every, keep_versions=cmd.keep_versions,
        device=cmd.device, seed=cmd.seed, metrics_port=cmd.metrics_port, prefetch=cmd.prefetch,
    )  # fmt: skip
    # every Redis operation of the service rides out an outage on its own (RedisRetry)
    service = AWACService(
        cfg, client=connect(url), run_id=cmd.run, replay=cmd.replay or cmd.run, capacity=cmd.replay_capacity
    )
    port = service.metrics_port
    if port is not None:
        cmd.run_dir.mkdir(parents=True, exist_ok=True)
        sd = [{"targets": [f"127.0.0.1:{port}"], "labels": {"job": "structrl-awac", "run": cmd.run}}]
        (cmd.run_dir / "prometheus_targets.json").write_text(json.dumps(sd, indent=2))
    agent = service.learner.agent
    log.info("AWAC learner for run %s on %s (resumed from %s), exploration %s, version %d, metrics on %s", cmd.run,
             agent.policy.task, service.resumed_from, agent.exploration.to_dict(), service.version, port)  # fmt: skip
    return service
