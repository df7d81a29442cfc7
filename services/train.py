"""`structrl train`: PPO fine-tuning of an SFT flow policy on ManiSkill with Ray and Redis.

The composition root of a training run. It starts (or joins) Ray and Redis, creates the learner
actor, the rollout actors and an evaluation actor, drives updates until the env-step budget is
spent, evaluates on fixed seeds, checkpoints, and writes TensorBoard logs and a JSON-lines
history. The learner and every rollout actor record their metrics through ray.util.metrics, which
each Ray node's metrics agent exports on its metrics-export port (a local Ray's is
`--ray-metrics-export-port`); the trainer writes where Prometheus finds those agents to
<run_dir>/ray_metrics.json (services.metrics.write_ray_discovery). The actors also serve their
own registries, their addresses (from Redis) in <run_dir>/prometheus_targets.json.

A pi0 / pi0.5 checkpoint trains the same way: every actor builds its env from the policy
(`Agent.observe_in`: its cameras at its image size, the task's prompt), the segments carry the
frames by camera and the prompt, and the learner encodes them (`structrl.learners.ppo`). A
multi-task checkpoint trains one of its tasks (`task`, default its first) with that task's
statistics.

Locally (`ray.init()` on this machine, a redis-server it starts itself) or on a cluster
(`RAY_ADDRESS`, `REDIS_URL`; `ray job submit -- structrl train ...`).

SIGTERM or SIGINT (Ctrl-C) ends a run after the update in progress: a final checkpoint and
summary.json are written, the run is marked "stopped" in the registry, and the actors, a local
Ray and a local redis-server are stopped; the same command resumes it. A second signal stops at
once (the newest periodic checkpoint stays).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from services.learner.ppo import PPOLearnerConfig, PPOLearnerService
from services.metrics import write_ray_discovery
from services.presets import TASKS, method
from services.process import StopSignals, init_process, keep_signal_handlers, stop_on_signals
from services.provenance import with_source
from services.rollout.worker import RolloutWorker, WorkerConfig, rollout_image_codec
from services.store import RunRegistry, WeightStore, connect, local_redis_server
from services.store.keys import run_key
from services.store.memory import DEFAULT_MAXMEMORY, parse_bytes
from services.store.retry import UNREACHABLE, RedisRetry, require_redis
from structrl.checkpoint import load_task_checkpoint
from structrl.envs.maniskill import EnvSpec
from structrl.learners.ppo import PPOConfig

COLLECTIONS = ("async", "lockstep")  # TrainConfig.collection


@dataclass(frozen=True)
class TrainConfig:
    """A training run. Methods: structrl, gaussian, flow_sde, flow_noise, flow_sde_structured,
    structrl_rho_low; the task and its horizon come from the SFT checkpoint and the task presets."""

    checkpoint: str  # SFT checkpoint to fine-tune (a small decoder on the state, or a pi0 / pi0.5)
    task: str | None = None  # a multi-task checkpoint's task to train on (default: its first)
    method: str = "structrl"
    sigma: float | None = None  # base noise level; None: the method preset's
    # the paper's ablation (c) for action-space methods: last_last (the default replay), 2ndlast_2ndlast,
    # 2ndlast_last, random_last (<training replay>_<inference>; see structrl.exploration.CONSISTENCY_VARIANTS)
    consistency: str | None = None
    denoise_steps: int | None = None  # T for the run instead of the checkpoint's (ablation d)
    workers: int = 2
    # rollout simulation: "cpu" (one ManiSkill process per worker), "gpu" (each worker steps
    # envs_per_worker GPU-vectorised envs as one batch) or "auto" (gpu when the cluster has one)
    sim_backend: str = "auto"
    envs_per_worker: int = 64  # GPU backend only; the learner then takes segments_per_update x this
    segment_chunks: int | None = None  # chunks per pushed segment; None: the task preset's
    # segments (of segment_chunks chunks) per PPO update: 24 x 32 chunks = 768 chunk transitions;
    # 8 (256 transitions) left the gradient noise-dominated on PushCube (docs/RESULTS.md)
    segments_per_update: int = 24
    # how a VLA segment's frames travel through the rollout queue: zstd or png (lossless files;
    # zstd decodes >10x faster for the same bytes, bench/replay_bench.py) or raw (no encoding cost)
    rollout_images: str = "zstd"

    total_env_steps: int = 20_000
    max_iterations: int | None = None
    eval_every: int = 10  # iterations
    eval_episodes: int = 20
    eval_seed: int = 100_000
    checkpoint_every: int = 10
    max_episode_steps: int | None = None  # None: the task preset's
    reward_mode: str | None = None  # None: the task preset's
    ppo: PPOConfig = field(default_factory=PPOConfig)
    max_staleness: int = 1  # async collection: segments up to this many versions behind are used
    # "async": workers collect without pause, each with the newest weights it has, and the learner
    # takes the first segments to arrive (up to max_staleness versions old); "lockstep": every
    # update takes segments_per_update / workers segments from each worker, all collected with
    # the current version (staleness 0), in worker order, so that on the CPU backend a run is a
    # function of its configuration and seed (docs/ARCHITECTURE.md, "Lock-step collection")
    collection: str = "async"
    keep_versions: int | None = 50  # weight versions kept in Redis (and every queued evaluation's)
    seed: int = 0
    run_id: str | None = None  # default: <method>-<task>-s<seed>
    out_dir: str = "runs/train"
    redis_url: str | None = None  # default: $REDIS_URL, else a local redis-server
    # the local redis-server's memory budget ("2gb", "512mb"): past it writes are refused, nothing is evicted
    redis_maxmemory: str = DEFAULT_MAXMEMORY
    ray_address: str | None = None  # default: $RAY_ADDRESS, else a local Ray
    # a local Ray's metrics-export port (its metrics agent's Prometheus endpoint); None: a free port
    # that Ray picks (two runs on one machine never collide); either way <run_dir>/ray_metrics.json names it
    ray_metrics_export_port: int | None = None
    torch_threads: int = 1
    tensorboard: bool = True

    def __post_init__(self) -> None:
        method(self.method, self.sigma, consistency=self.consistency, denoise_steps=self.denoise_steps)  # validates
        if self.workers < 1 or self.segments_per_update < 1 or self.total_env_steps < 1:
            raise ValueError("workers, segments_per_update and total_env_steps must be >= 1")
        if self.keep_versions is not None and self.keep_versions < 1:
            raise ValueError(f"keep_versions must be >= 1 or None, got {self.keep_versions}")
        if self.sim_backend not in ("auto", "cpu", "gpu"):
            raise ValueError(f"sim_backend must be auto, cpu or gpu, got {self.sim_backend!r}")
        if self.envs_per_worker < 1:
            raise ValueError("envs_per_worker must be >= 1")
        if self.eval_every < 1 or self.checkpoint_every < 1:
            raise ValueError("eval_every and checkpoint_every must be >= 1")
        rollout_image_codec(self.rollout_images)  # validates
        parse_bytes(self.redis_maxmemory)
        if self.collection not in COLLECTIONS:
            raise ValueError(f"collection must be one of {list(COLLECTIONS)}, got {self.collection!r}")
        if self.collection == "lockstep" and self.segments_per_update % self.workers:
            raise ValueError(f"collection 'lockstep' needs segments_per_update ({self.segments_per_update}) "
                             f"to be a multiple of workers ({self.workers})")  # fmt: skip

    @property
    def staleness(self) -> int:
        """The staleness the queue admits: max_staleness, or 0 in lock step."""
        return 0 if self.collection == "lockstep" else self.max_staleness


@dataclass
class Run:
    """What a started run is made of (handles to actors, the store client)."""

    config: TrainConfig
    run_id: str
    run_dir: Path
    redis_url: str
    learner: object
    workers: list
    worker_refs: list
    evaluator: object
    env: EnvSpec
    restarts: int = 0


class Evaluator:
    """Evaluates a published policy version on fixed seeds (deterministic chunks), in an env that
    observes what the policy reads (`Agent.observe_in`)."""

    def __init__(self, checkpoint: str, exploration, env: EnvSpec, *, redis_url: str, run_id: str, threads: int = 1,
                 task: str | None = None):  # fmt: skip
        from structrl.agent import Agent

        init_process(torch_threads=threads)  # the Ray actor's process starts here
        self.agent = Agent.from_checkpoint(load_task_checkpoint(checkpoint, task), exploration).eval()
        self.weights = WeightStore(connect(redis_url), run_id)
        self.redis = RedisRetry("evaluator")
        self.env = self.agent.observe_in(env)

    def ping(self) -> dict:
        return {"evaluator": True}

    def evaluate(self, version: int, seeds: list[int]) -> dict:
        from structrl.evaluation import evaluate

        try:
            v, tensors, config = self.redis(lambda: self.weights.load(version))
        finally:
            self.redis(lambda: self.weights.unpin(version))  # pinned by the trainer when it queued this evaluation
        self.agent.load_versioned(tensors, config, source=f"version {v}")
        report = evaluate(lambda obs, gen: self.agent.act(obs, generator=gen, explore=False)[0], self.env, seeds)
        return {"version": v, "success_at_end": report.success_at_end, "success_once": report.success_once,
                "mean_length": report.mean_length, "episodes": report.num_episodes}  # fmt: skip


class Trainer:
    """Drives one run; `run()` does everything, the parts are public for tests and tools."""

    def __init__(self, cfg: TrainConfig, *, log=print) -> None:
        self.cfg = cfg
        self.log = log
        ckpt = load_task_checkpoint(cfg.checkpoint, cfg.task)  # fails early on a bad checkpoint or task
        if getattr(ckpt.model_config, "use_rgb", False):
            raise ValueError(f"{cfg.checkpoint}: a {ckpt.family} policy that reads the rgb image; PPO's rollout "
                             "segments carry the state and a VLA's named cameras (train a state policy or a "
                             "pi0 / pi0.5, or evaluate this one)")  # fmt: skip
        self.task = ckpt.policy.task
        preset = TASKS[self.task]
        self.env = EnvSpec(
            task=self.task, control_mode=ckpt.policy.control_mode, backend="cpu",
            max_episode_steps=cfg.max_episode_steps or preset.max_episode_steps,
            reward_mode=cfg.reward_mode or preset.reward_mode,
        )  # fmt: skip
        # rollouts with a dense reward run to the horizon (see EnvSpec.ignore_terminations);
        # evaluation keeps the task's own episode end and reports success
        self.train_env = replace(self.env, ignore_terminations="dense" in (self.env.reward_mode or ""))
        self.segment_chunks = cfg.segment_chunks or preset.segment_chunks
        self.exploration = method(cfg.method, cfg.sigma, stats=ckpt.stats, consistency=cfg.consistency,
                                  denoise_steps=cfg.denoise_steps)  # fmt: skip
        self.run_id = cfg.run_id or f"{cfg.method}-{self.task}-s{cfg.seed}"
        self._weights: WeightStore | None = None  # for pinning queued evaluations (made on first use)
        self._evaluated: set[int] = set()  # versions queued for evaluation by this run
        self.redis = RedisRetry("trainer")  # a Redis outage pauses the run (see services.store.retry)
        self.run_dir = Path(cfg.out_dir) / self.run_id
        self.stack = ExitStack()
        self.run: Run | None = None
        self._registry: RunRegistry | None = None  # once the run is registered
        self._started_ray = False

    # -- infrastructure ----------------------------------------------------------------------
    def _redis(self) -> str:
        url = self.cfg.redis_url or os.environ.get("REDIS_URL")
        if url:
            require_redis(url, source="--redis-url" if self.cfg.redis_url else "REDIS_URL")
            return url
        # durable across restarts of this command, so a resumed run keeps its weight versions
        return self.stack.enter_context(local_redis_server(data_dir=self.run_dir / "redis", persistent=True,
                                                           maxmemory=self.cfg.redis_maxmemory))

    def _ray(self) -> None:
        import ray

        if ray.is_initialized():
            return
        address = self.cfg.ray_address or os.environ.get("RAY_ADDRESS")
        # ray.init sets a SIGTERM handler of its own (exit at once); this process keeps its own, so a
        # SIGTERM stops the run as a Ctrl-C does
        self._started_ray = True  # before init: a stop during it still shuts down what it started
        with keep_signal_handlers():
            if address:
                ray.init(address=address, logging_level="WARNING")
            else:
                # address="local": a new local instance, never a `ray start` cluster found on the machine
                ray.init(address="local", num_cpus=max(2, os.cpu_count() or 2), include_dashboard=False,
                         logging_level="WARNING", _metrics_export_port=self.cfg.ray_metrics_export_port)  # fmt: skip

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> Run:
        import ray

        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        redis_url = self._redis()
        self._ray()
        registry = RunRegistry(connect(redis_url))
        config_json = json.loads(json.dumps(asdict(cfg), default=str))
        with contextlib.suppress(Exception):  # an existing run (resume) keeps its record
            registry.create(self.run_id, config_json)
        self._registry = registry
        registry.set_status(self.run_id, "running")
        config_path = self.run_dir / "config.json"  # with the source commit of every start
        config_path.write_text(json.dumps(with_source(config_json, config_path), indent=2))

        gpu = 1 if _cluster_has_gpu() else 0
        sim_gpu = cfg.sim_backend == "gpu" or (cfg.sim_backend == "auto" and gpu)
        if sim_gpu and not gpu:
            raise RuntimeError("sim_backend='gpu' but the Ray cluster has no GPU")
        train_env = replace(self.train_env, backend="gpu", num_envs=cfg.envs_per_worker) if sim_gpu else self.train_env
        envs = train_env.num_envs
        learner_cfg = PPOLearnerConfig(
            checkpoint=cfg.checkpoint, task=cfg.task, run_dir=str(self.run_dir), exploration=self.exploration,
            ppo=cfg.ppo, segments_per_update=cfg.segments_per_update * envs, max_staleness=cfg.staleness,
            keep_versions=cfg.keep_versions, torch_threads=cfg.torch_threads, seed=cfg.seed,
        )  # fmt: skip
        learner = (
            ray.remote(PPOLearnerService)
            .options(num_cpus=0.5, num_gpus=0.5 * gpu if sim_gpu else gpu)  # one GPU: learner + simulators
            .remote(learner_cfg, redis_url=redis_url, run_id=self.run_id)
        )
        ray.get(learner.state.remote())  # the first version is published before workers start
        worker_cfg = WorkerConfig(
            checkpoint=cfg.checkpoint, env=train_env, task=cfg.task, rollout_images=cfg.rollout_images,
            exploration=self.exploration, segment_chunks=self.segment_chunks, max_staleness=cfg.staleness,
            torch_threads=cfg.torch_threads,
            segments_per_version=cfg.segments_per_update // cfg.workers if cfg.collection == "lockstep" else None,
        )  # fmt: skip
        # max_concurrency=2: `ping` answers while `run` collects (two threads in the actor)
        worker_gpus = 0.5 / cfg.workers if sim_gpu else 0
        worker_cls = ray.remote(RolloutWorker).options(num_cpus=0.5, num_gpus=worker_gpus, max_restarts=-1,
                                                       max_task_retries=0, max_concurrency=2)  # fmt: skip
        workers = [
            worker_cls.remote(worker_cfg, redis_url=redis_url, run_id=self.run_id, index=i, seed=cfg.seed * 1000 + i)
            for i in range(cfg.workers)
        ]
        evaluator = ray.remote(Evaluator).options(num_cpus=0.25).remote(
            cfg.checkpoint, self.exploration, self.env, redis_url=redis_url, run_id=self.run_id,
            threads=cfg.torch_threads, task=cfg.task,
        )  # fmt: skip
        # constructed (envs made, metrics served, the evaluator's imports done) before any
        # collection starts, so no actor's start-up runs inside the first update's window
        self._wait_ready([*workers, evaluator])
        refs = [w.run.remote() for w in workers]
        self.run = Run(cfg, self.run_id, self.run_dir, redis_url, learner, workers, refs, evaluator, self.env)
        self._write_targets()
        return self.run

    def _write_targets(self) -> None:
        """Prometheus file_sd targets for the learner and every rollout actor, and where Ray's
        metrics agents are (the nodes may have changed)."""
        write_ray_discovery(self.run_dir)
        client = connect(self.run.redis_url)
        raw = self.redis(lambda: client.hgetall(run_key(self.run_id, "metrics_targets")))
        targets = {k.decode(): v.decode() for k, v in raw.items()}
        sd = [{"targets": [addr], "labels": {"job": "structrl", "component": name, "run": self.run_id}}
              for name, addr in sorted(targets.items())]  # fmt: skip
        (self.run_dir / "prometheus_targets.json").write_text(json.dumps(sd, indent=2))

    def check_workers(self) -> None:
        """Resubmit the collection loop of any worker whose loop ended with an error (the actor
        died; Ray restarts it)."""
        import ray

        run = self.run
        done, _ = ray.wait(run.worker_refs, num_returns=len(run.worker_refs), timeout=0)
        dead = []
        for ref in done:
            i = run.worker_refs.index(ref)
            try:
                ray.get(ref)
            except (
                ray.exceptions.RayActorError,
                ray.exceptions.RayTaskError,
                ray.exceptions.ActorUnavailableError,
            ) as e:
                run.restarts += 1
                self.log(f"rollout worker {i} died ({type(e).__name__}); restarted by Ray, resuming collection")
            dead.append(i)
        if dead:
            self._wait_ready([run.workers[i] for i in dead])
            self._write_targets()  # a restarted actor serves its metrics on a new port
        for i in dead:
            run.worker_refs[i] = run.workers[i].run.remote()

    @staticmethod
    def _wait_ready(actors: list, timeout: float = 120.0) -> None:
        """Block until every actor answers a ping (a restarting one is briefly unavailable)."""
        import ray

        deadline = time.monotonic() + timeout
        for actor in actors:
            while True:
                try:
                    ray.get(actor.ping.remote())
                    break
                except ray.exceptions.ActorUnavailableError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)

    def kill_worker(self, i: int) -> None:
        """Kill rollout actor i as a crash would (Ray restarts it). For fault tests."""
        import ray

        ray.kill(self.run.workers[i], no_restart=False)

    def iterate(self) -> dict:
        import ray

        self.check_workers()
        return ray.get(self.run.learner.step.remote())

    def run_loop(self, *, stop: StopSignals | None = None) -> dict:
        """Update until the env-step budget (or max_iterations) is spent, evaluating and
        checkpointing on the way; returns the run's summary (also in summary.json and the registry).

        With `stop` (from `stop_on_signals`), a SIGTERM or SIGINT ends the loop after the update in
        progress: the evaluations done so far are recorded, a final checkpoint and summary.json are
        written, the run is marked "stopped" and `Stopped` is raised. A second signal stops at once.
        """
        stop = stop or StopSignals()  # never requested: the loop runs to its budget
        run = self.run or self.start()
        with stop.deferred():  # from here a signal ends the loop between updates, never inside one
            return self._loop(run, stop)

    def _loop(self, run: Run, stop: StopSignals) -> dict:
        import ray

        cfg = self.cfg
        tb = self._tensorboard()
        history = (self.run_dir / "history.jsonl").open("a")
        evals = (self.run_dir / "evals.jsonl").open("a")
        seeds = [cfg.eval_seed + i for i in range(cfg.eval_episodes)]
        state = ray.get(run.learner.state.remote())
        registry = RunRegistry(connect(run.redis_url))
        if state["resumed_from"]:
            self.log(f"resumed from {state['resumed_from']} at iteration {state['iteration']}, "
                     f"{state['env_steps']} env steps, version {state['version']}")  # fmt: skip
        pending: list = []
        self._queue_eval(pending, state["env_steps"], state["version"], seeds)
        last_eval = float("nan")
        t_start, steps_start = time.perf_counter(), state["env_steps"]
        stats = {"env_steps": state["env_steps"], "iteration": state["iteration"], "version": state["version"]}
        try:
            while not stop.requested and stats["env_steps"] < cfg.total_env_steps and (
                cfg.max_iterations is None or stats["iteration"] < cfg.max_iterations
            ):
                stats = self.iterate()
                stats["worker_restarts"] = run.restarts
                history.write(json.dumps(_jsonable(stats)) + "\n")
                history.flush()
                if tb is not None:
                    for k, v in stats.items():
                        if isinstance(v, int | float) and np.isfinite(v):
                            tb.add_scalar(f"train/{k}", v, stats["env_steps"])
                it = stats["iteration"]
                if it % cfg.eval_every == 0:
                    self._queue_eval(pending, stats["env_steps"], stats["version"], seeds)
                if it % cfg.checkpoint_every == 0:
                    ray.get(run.learner.save.remote())
                last_eval = self._drain(pending, evals, tb, block=False, last=last_eval)
                rate = (stats["env_steps"] - steps_start) / (time.perf_counter() - t_start)
                self.log(
                    f"it {it:4d} | env steps {stats['env_steps']:7d} | train success {stats['success_rate']:.2f} "
                    f"| eval {last_eval:.2f} | {rate:5.0f} steps/s | v{stats['version']} "
                    f"| kl {stats.get('approx_kl', 0):.3f} | sigma {stats.get('sigma_mean', 0):.3f}"
                )
            if not stop.requested:  # the final evaluation; a stopped run keeps the ones done
                self._queue_eval(pending, stats["env_steps"], stats["version"], seeds)
            path = ray.get(run.learner.save.remote())
            last_eval = self._drain(pending, evals, tb, block=not stop.requested, last=last_eval)
            status = "stopped" if stop.requested else "finished"
            summary = {"run_id": self.run_id, "task": self.task, "method": cfg.method, "seed": cfg.seed,
                       "env_steps": stats["env_steps"], "iterations": stats["iteration"],
                       "version": stats["version"], "final_eval_success": last_eval, "checkpoint": path,
                       "worker_restarts": run.restarts, "run_dir": str(self.run_dir),
                       "status": status}  # fmt: skip
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))  # before Redis can stall
            self._release(pending)
            self.redis(lambda: registry.update_summary(self.run_id, summary))
            self.redis(lambda: registry.set_status(self.run_id, status))
        except BaseException as e:
            with contextlib.suppress(*UNREACHABLE):  # the error that ended the run is the one to see
                self._release(pending)
            self.mark_ended(e, stop)
            raise
        finally:
            history.close()
            evals.close()
            if tb is not None:
                tb.close()
        if stop.requested:
            self.log(f"stopped by {stop.name} at iteration {stats['iteration']} ({stats['env_steps']} env steps); "
                     f"checkpoint {path}")  # fmt: skip
        stop.check()
        return summary

    def _release(self, pending: list) -> None:
        """Unpin the versions of evaluations that will not run (the evaluator unpins the ones it loads)."""
        while pending:
            _, version, _ = pending.pop()
            self._weights.unpin(version)

    def mark_ended(self, error: BaseException, stop: StopSignals) -> None:
        """Mark a run that `error` ended: "stopped" when a stop was requested (a signal, or Ctrl-C
        as a KeyboardInterrupt), else "failed". One try: Redis may be what failed."""
        if self._registry is None:
            return
        stopped = stop.requested or isinstance(error, KeyboardInterrupt)
        with contextlib.suppress(*UNREACHABLE):
            if self._registry.get(self.run_id)["status"] in ("created", "running"):
                self._registry.set_status(self.run_id, "stopped" if stopped else "failed")

    def _queue_eval(self, pending: list, env_steps: int, version: int, seeds: list[int]) -> None:
        """Queue an evaluation of `version` unless it has one (the last iteration's periodic one,
        say); the version is pinned in the weight store until the evaluator has loaded it, so the
        learner's pruning cannot delete it while it waits."""
        if version in self._evaluated:
            return
        self._evaluated.add(version)
        if self._weights is None:
            self._weights = WeightStore(connect(self.run.redis_url), self.run_id)
        self.redis(lambda: self._weights.pin(version))
        pending.append((env_steps, version, self.run.evaluator.evaluate.remote(version, seeds)))

    def _drain(self, pending, evals, tb, *, block: bool, last: float) -> float:
        import ray

        while pending:
            steps, _, ref = pending[0]
            ready, _ = ray.wait([ref], timeout=None if block else 0)
            if not ready:
                break
            pending.pop(0)
            res = ray.get(ref)
            res["env_steps"] = steps
            evals.write(json.dumps(res) + "\n")
            evals.flush()
            if tb is not None:
                tb.add_scalar("eval/success_at_end", res["success_at_end"], steps)
            self.run.learner.record_eval.remote(res["success_at_end"])
            last = res["success_at_end"]
        return last

    def _tensorboard(self):
        if not self.cfg.tensorboard:
            return None
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(self.run_dir / "tensorboard"))

    def close(self) -> None:
        import ray

        if self.run is not None:
            with contextlib.suppress(*UNREACHABLE):  # Redis may be gone; the actors go regardless
                registry = RunRegistry(connect(self.run.redis_url))
                if registry.get(self.run_id).get("status") == "running":  # a failed run stays failed
                    registry.set_status(self.run_id, "finished")
            for actor in [*self.run.workers, self.run.learner, self.run.evaluator]:
                with contextlib.suppress(Exception):  # the cluster may already be gone
                    ray.kill(actor, no_restart=True)
        if self._started_ray:
            ray.shutdown()
        self.stack.close()


def _cluster_has_gpu() -> bool:
    import ray

    return ray.cluster_resources().get("GPU", 0) >= 1


def _jsonable(d: dict) -> dict:
    return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in d.items()}


def train(cfg: TrainConfig, *, log=print) -> dict:
    """Run `cfg` to its end; returns its summary. SIGTERM or SIGINT stop it (see `Trainer.run_loop`;
    during start-up at once) and raise `Stopped`; either way the actors, a local Ray and a local
    redis-server are stopped before this returns or raises."""
    with stop_on_signals() as stop:
        trainer = Trainer(cfg, log=log)
        try:
            trainer.start()
            return trainer.run_loop(stop=stop)
        except BaseException as e:
            trainer.mark_ended(e, stop)  # a stop or failure during start-up; run_loop marks its own
            raise
        finally:
            with stop.shielded():  # a signal now must not cut the shutdown of Ray and Redis short
                trainer.close()


__all__ = ["Evaluator", "TrainConfig", "Trainer", "train"]
