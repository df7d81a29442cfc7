"""The `structrl` command: the composition root that wires config to objects.

Every subcommand is a function below whose one argument, a frozen config dataclass, gives its
flags; tyro builds each subcommand's parser and help from it:

  demos, sft, eval, dilution     demonstrations, few-shot SFT, evaluation, the dilution study
  train, sweep, plot, quickstart PPO fine-tuning with Ray and Redis, grids of runs, learning curves, all in a row
  import-checkpoint              a pi0 / pi0.5 checkpoint from openpi or LeRobot as ours
  serve, client-demo, robot-sim  the inference server, and two clients that drive episodes through it
  awac                           the off-policy AWAC learner on a robot's transitions
  stack up|down|status|restart   redis, the AWAC learner, the inference server and Prometheus as native processes

Configs validate in `__post_init__` and inputs (demos, checkpoints) are checked when they are
opened, before any work: a ValueError from either is reported as one line, `structrl <cmd>:
error: <message>`, with exit status 2 (STRUCTRL_DEBUG=1 raises it instead). Progress goes to the
terminal; results go to files whose paths are printed.

SIGTERM and SIGINT (Ctrl-C) stop every subcommand the same way (`services.process.stop_on_signals`):
what it started is stopped on the way out (`train` and `awac` finish the update in progress and
checkpoint first), `structrl <cmd>: stopped by SIGTERM` goes to stderr and the exit status is 0.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, TypeVar

import tyro
from tqdm import tqdm
from tyro.extras import SubcommandApp

from services import awac_run, client_demo, robot_sim, stack, sweep
from services import train as ppo_train
from services.import_checkpoint import ImportCheckpointConfig
from services.import_checkpoint import run_import_checkpoint as import_peer_checkpoint
from services.inference.config import ServeConfig
from services.plot import plot_heatmap, plot_runs
from services.process import Stopped, stop_on_signals
from structrl import dilution
from structrl.checkpoint import load_checkpoint
from structrl.data.demos import DemoConfig, generate_demos
from structrl.envs.maniskill import TASK_HORIZONS
from structrl.evaluation import evaluate
from structrl.exploration import METHODS
from structrl.learners.ppo import PPOConfig
from structrl.models.vla import VLA_PRESETS
from structrl.policy import FlowPolicy
from structrl.sft import SMALL_POLICY, ModelSize, SFTConfig, train_sft
from structrl.stats import binomial_se

T = TypeVar("T")
# A subcommand's config fields are its flags (`--checkpoint`, not `--cfg.checkpoint`); the fields of
# a config nested in it keep their prefix (`--model.width`).
Flags = Annotated[T, tyro.conf.arg(name="")]


def _progress(total: int, desc: str) -> tqdm:
    return tqdm(total=total, desc=desc, dynamic_ncols=True, file=sys.stderr)


def default_demo_dir(
    task: str, control_mode: str, num: int, seed: int, source: str = "planner", action_noise: float = 0.0,
    cameras: tuple[str, ...] = (), image_size: int = 64,
) -> Path:  # fmt: skip
    """data/demos/<task>/<mode>-n<N>-seed<S>, with "-corrector" (and "-noise<s>") after the mode
    for the scripted corrector's, and "-rgb<size>-<camera+camera>" for demos that record images."""
    tag = "" if source == "planner" else f"-{source}"
    tag += f"-noise{action_noise:g}" if action_noise > 0 else ""
    tag += f"-rgb{image_size}-{'+'.join(cameras)}" if cameras else ""
    return Path("data/demos") / task / f"{control_mode}{tag}-n{num}-seed{seed}"


# ---------------------------------------------------------------------------- demos
@dataclass(frozen=True)
class DemosConfig:
    """Which demonstrations `structrl demos` generates (a `DemoConfig`) and where it writes them."""

    task: str = "PushCube-v1"
    n: int = 10
    seed: int = 0
    control_mode: str = "pd_ee_delta_pose"
    workers: int = 1
    source: str = "auto"  # planner | corrector | auto (the corrector for in-hand starts)
    action_noise: float = 0.0  # corrector only: executed pos/rot actions get this noise, labels do not (DART)
    # record these cameras' RGB frames (base; hand: the wrist-camera Panda) at image_size, for VLA policies
    cameras: tuple[str, ...] = ()
    image_size: int = 64
    out: str | None = None  # default: data/demos/<task>/<mode>[-corrector]-n<N>-seed<S>


def run_demos(cfg: Flags[DemosConfig]) -> Path:
    """Generate successful demonstrations from ManiSkill's motion-planning solutions (or, for
    PlugCharger-v1's in-hand start, from its scripted corrector)."""
    demos = DemoConfig(task=cfg.task, num_demos=cfg.n, seed=cfg.seed, control_mode=cfg.control_mode,
                       workers=cfg.workers, source=cfg.source, action_noise=cfg.action_noise, cameras=cfg.cameras,
                       image_size=cfg.image_size)  # fmt: skip
    out = Path(cfg.out) if cfg.out else default_demo_dir(cfg.task, cfg.control_mode, cfg.n, cfg.seed,
                                                         demos.resolved_source, demos.action_noise, cfg.cameras,
                                                         cfg.image_size)  # fmt: skip
    bar = _progress(cfg.n, f"demos {cfg.task}")

    def on_progress(ok: int, attempts: int) -> None:
        bar.n = ok
        bar.set_postfix(attempts=attempts, success_rate=f"{ok / attempts:.2f}")
        bar.refresh()

    try:
        path = generate_demos(demos, out, on_progress=on_progress)
    finally:
        bar.close()
    manifest = json.loads((path / "manifest.json").read_text())
    print(
        f"wrote {manifest['num_demos']} demos ({manifest['demos_per_second']:.2f}/s, "
        f"lengths {min(manifest['lengths'])}-{max(manifest['lengths'])}) to {path}"
    )
    return path


# ---------------------------------------------------------------------------- sft
def run_sft(cfg: Flags[SFTConfig]) -> Path:
    """Few-shot SFT: flow-matching behaviour cloning of a flow policy (the small decoder, or a pi0 / pi0.5
    preset with --policy) on the demonstrations of one task or several (resumes by default)."""
    bar: tqdm | None = None  # made at the first step: an input refused before it prints only the error

    def on_step(p) -> None:
        nonlocal bar
        if bar is None:
            bar = _progress(cfg.steps, "sft")
            bar.n = p.step - 1
        bar.update(1)
        if p.step % 20 == 0:
            bar.set_postfix(loss=f"{p.loss:.4f}", lr=f"{p.lr:.1e}")

    try:
        path = train_sft(cfg, on_step=on_step)
    finally:
        if bar is not None:
            bar.close()
    print(f"checkpoint: {path}")
    return path


# ---------------------------------------------------------------------------- eval
@dataclass(frozen=True)
class EvalConfig:
    """Which checkpoint `structrl eval` evaluates, on which seeds, and where the report goes."""

    checkpoint: str
    episodes: int = 50
    seed: int = 100_000  # evaluation seeds are seed, seed+1, ... (disjoint from demo seeds)
    task: str | None = None  # a multi-task checkpoint's task to evaluate (default: its first)
    videos: int = 0  # record the first N episodes: an MP4 each at the control frequency, and a grid of them
    out: str | None = None  # JSON report path; default: <checkpoint>/eval.json
    max_episode_steps: int | None = None
    denoise_steps: int | None = None  # override the checkpoint's T (the ODE is valid at any T)
    execute_steps: int | None = None  # receding horizon: run only the first k actions of each chunk
    explore: str | None = None
    """evaluate the exploring policy of this method (the actions rollout workers execute, noise
    included) instead of the deterministic one: what the noise costs before RL"""
    sigma: float | None = None  # --explore's base noise level (default: the method preset's)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"--execute-steps must be >= 1, got {self.execute_steps}")
        if self.explore is not None and self.explore not in METHODS:
            raise ValueError(f"--explore: unknown method {self.explore!r}; known: {', '.join(METHODS)}")
        if self.sigma is not None and self.explore is None:
            raise ValueError("--sigma is the base noise level of --explore METHOD; name the method")
        if self.sigma is not None and not self.sigma > 0:
            raise ValueError(f"--sigma must be > 0, got {self.sigma}")


def eval_act(cfg: EvalConfig, ckpt, policy: FlowPolicy):
    """(the ActFn `structrl eval` runs, the exploration it runs with or None): the deterministic
    policy, or with --explore the agent of that method around the policy's own model (built once: a
    VLA is in memory once). A checkpoint that saved the same exploration keeps its noise head;
    --denoise-steps then replaces only the Euler steps."""
    k = cfg.execute_steps
    if cfg.explore is None:
        return (lambda obs, gen: policy.act(obs, generator=gen)[:, :k]), None
    from services.presets import checkpoint_exploration
    from structrl.agent import MODEL_PREFIX, Agent, saved_exploration

    # a trained run's own scales and noise head when it saved this method and no --sigma is given
    exploration = checkpoint_exploration(ckpt, cfg.explore, cfg.sigma)
    heads = bool(ckpt.extra_weights) and saved_exploration(ckpt) == exploration  # as `Agent.from_checkpoint`
    steps = exploration.denoise_steps or ckpt.policy.denoise_steps
    if cfg.denoise_steps is not None and cfg.denoise_steps != steps:
        exploration = dataclasses.replace(exploration, denoise_steps=cfg.denoise_steps)
    agent = Agent(policy.model, ckpt.stats, ckpt.policy, exploration)
    if heads:  # the saved heads have the same names at any T; the model's tensors are the policy's own
        own = {name: t for name, t in agent.state_dict().items() if name.startswith(MODEL_PREFIX)}
        agent.load_tensors({**own, **ckpt.extra_weights})
    agent = agent.to(cfg.device)
    return (lambda obs, gen: agent.act(obs, generator=gen)[0][:, :k]), exploration


def run_eval(cfg: Flags[EvalConfig]) -> dict:
    """Evaluate a checkpoint's deterministic policy (or, with --explore, its exploring one) on N fixed seeds."""
    ckpt = load_checkpoint(cfg.checkpoint)
    if cfg.task is not None:
        ckpt = ckpt.for_task(cfg.task)
    policy = FlowPolicy.from_checkpoint(ckpt, device=cfg.device)
    if cfg.denoise_steps is not None:
        policy.config = dataclasses.replace(policy.config, denoise_steps=cfg.denoise_steps)
    # the policy's observation: a VLA's cameras rendered at its image size, and its task's prompt
    spec = policy.env_spec(max_episode_steps=cfg.max_episode_steps, backend="cpu")
    # an exploring evaluation does not replace the checkpoint's deterministic one
    default = f"eval-explore-{cfg.explore}.json" if cfg.explore else "eval.json"
    out = Path(cfg.out) if cfg.out else Path(ckpt.path) / default
    bar = _progress(cfg.episodes, f"eval {spec.task}")
    wins = 0

    def on_episode(r) -> None:
        nonlocal wins
        wins += r.success_at_end
        bar.update(1)
        bar.set_postfix(success=f"{wins / bar.n:.2f}")

    act, exploration = eval_act(cfg, ckpt, policy)
    try:
        report = evaluate(
            act,
            spec,
            [cfg.seed + i for i in range(cfg.episodes)],
            video_dir=out.parent / "videos",
            num_videos=cfg.videos,
            on_episode=on_episode,
        )
    finally:
        bar.close()
    result = report.to_dict()
    result["checkpoint"] = str(ckpt.path)
    result["execute_steps"] = cfg.execute_steps
    result["explore"] = None if exploration is None else exploration.to_dict()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(
        f"{spec.task}: success at end {report.success_at_end:.1%}, success once {report.success_once:.1%} "
        f"over {report.num_episodes} episodes ({report.env_steps_per_second:.0f} env steps/s); report: {out}"
    )
    for v in report.videos:
        print(f"video: {v}")
    if report.grid_video:
        print(f"grid video: {report.grid_video}")
    return result


# ---------------------------------------------------------------------------- dilution
@dataclass(frozen=True)
class DilutionRunConfig:
    """The dilution study (`structrl.dilution.DilutionConfig`) on one checkpoint, and where it writes."""

    checkpoint: str
    study: Flags[dilution.DilutionConfig] = field(default_factory=dilution.DilutionConfig)
    out: str | None = None  # directory; default: <checkpoint>/dilution


def run_dilution(cfg: Flags[DilutionRunConfig]) -> dict:
    """The structured-noise dilution study on an SFT checkpoint (paper Tables A2/A3)."""
    ckpt = load_checkpoint(cfg.checkpoint)
    policy = FlowPolicy.from_checkpoint(ckpt)
    spec = policy.env_spec(backend="cpu")
    obs = dilution.collect_observations(policy, spec, cfg.study.num_obs, seed=100_000 + cfg.study.seed)
    results = dilution.run_dilution(policy.model, policy.observation(obs), policy.config.denoise_steps, cfg.study)
    results["checkpoint"] = str(ckpt.path)
    results["task"] = spec.task
    out = Path(cfg.out) if cfg.out else Path(ckpt.path) / "dilution"
    out.mkdir(parents=True, exist_ok=True)
    (out / "dilution.json").write_text(json.dumps(results, indent=2))
    dilution.plot(results, out / "dilution.png")
    print(f"{spec.task}, checkpoint {ckpt.path}")
    print(dilution.format_tables(results))
    print(f"results: {out / 'dilution.json'}; figure: {out / 'dilution.png'}")
    return results


# ---------------------------------------------------------------------------- train / plot
def run_train(cfg: Flags[ppo_train.TrainConfig]) -> dict:
    """PPO fine-tuning of an SFT checkpoint on ManiSkill with Ray rollout actors and Redis."""
    summary = ppo_train.train(cfg)
    print(f"finished {summary['run_id']}: {summary['env_steps']} env steps, final eval success "
          f"{summary['final_eval_success']:.2f}; run directory {summary['run_dir']}")  # fmt: skip
    return summary


@dataclass(frozen=True)
class PlotConfig:
    """Which runs `structrl plot` draws (learning curves), or which sweep report (a heat map), and
    into which PNG."""

    runs: tuple[str, ...] = ()  # run directories (runs/train/<run_id>, docs/data/<sweep>/<run_id>)
    out: str = "runs/plots/learning_curves.png"
    title: str = ""
    report: str | None = None  # a sweep's report.json: a heat map of held-out success over --x and --y
    x: str = "sigma"
    y: str = "ppo.actor_lr"
    # the curves' series: a key of the runs' evals.jsonl, or of their history.jsonl (per update:
    # sigma_pos, noise_lag1_pos, jerk_executed, approx_kl, ...)
    metric: str = "success_at_end"

    def __post_init__(self) -> None:
        if bool(self.runs) == bool(self.report):
            raise ValueError("give --runs (learning curves) or --report (a sweep's heat map), not both or neither")


def run_plot(cfg: Flags[PlotConfig]) -> dict:
    """Learning curves (success against env steps, mean and spread over seeds) of runs in one PNG,
    or a sweep's heat map of held-out success over two of its settings."""
    if cfg.report:
        cells = plot_heatmap(json.loads(Path(cfg.report).read_text()), Path(cfg.out), x=cfg.x, y=cfg.y,
                             title=cfg.title)  # fmt: skip
        for k, v in cells.items():
            print(f"{k:50s} held-out success {v:.2f}")
        print(f"plot: {cfg.out}")
        return cells
    summary = plot_runs([Path(r) for r in cfg.runs], Path(cfg.out), title=cfg.title, metric=cfg.metric)
    for m, s in summary.items():
        print(f"{m:40s} seeds {s['seeds']}  final {cfg.metric} mean {s['final_mean']:.4g} "
              f"[{s['final_min']:.4g}, {s['final_max']:.4g}]")  # fmt: skip
    print(f"plot: {cfg.out}")
    return summary


@dataclass(frozen=True)
class SweepConfig:
    """A sweep spec (YAML; see services/sweep.py) and whether to run it or only report on it."""

    spec: str
    report_only: bool = False  # print and write the report of the finished runs; start nothing
    dry_run: bool = False  # print the train commands of the unfinished runs; start nothing


def run_sweep(cfg: Flags[SweepConfig]) -> dict:
    """Run a grid of PPO runs (methods x settings x seeds) one after another, each followed by a
    held-out evaluation; resumable (finished runs are skipped); then report every arm."""
    spec = sweep.load_spec(cfg.spec)
    out = {} if cfg.report_only else sweep.run_sweep(spec, dry_run=cfg.dry_run)
    if not cfg.dry_run:
        out["report"] = sweep.report(spec)
    return out


# ---------------------------------------------------------------------------- quickstart
# The VLAs `structrl quickstart --policy` runs, and the cameras their demos and rollouts render (the
# base camera and the wrist camera). pi0 / pi05 at openpi's sizes from random weights are not a
# quickstart: `structrl sft --init-from` an imported checkpoint instead.
QUICKSTART_VLAS = ("pi0-tiny", "pi05-tiny")
QUICKSTART_CAMERAS = ("base", "hand")


@dataclass(frozen=True)
class QuickstartBudget:
    """The size of each stage of `structrl quickstart`: what a QuickstartConfig field left None takes."""

    demos: int
    sft_steps: int
    eval_episodes: int
    train_env_steps: int
    segment_chunks: int | None  # chunks per rollout segment; None: the task preset's
    segments_per_update: int


# The small decoder's: the job README and docs/RESULTS.md report (8.5 min on 2 vCPUs, 50 -> 72 %).
SMALL_BUDGET = QuickstartBudget(demos=10, sft_steps=2000, eval_episodes=50, train_env_steps=100_000,
                                segment_chunks=None, segments_per_update=24)  # fmt: skip
# A tiny VLA's, for about 20 min on this shared 2-core CPU (19 min at a load average of 6-9: demos
# 3, SFT 1, each evaluation 2-3, PPO 10 of which the run's last evaluation 3), where a rendered
# rollout worker ran 1-5 env steps/s (observing every action; `step_chunk` now renders once a chunk,
# ~4x that) and a demo with both cameras takes 20-90 s, load dependent: 5
# demos, 1000 SFT steps of batch 32, 5 held-out episodes per evaluation and 1280 env steps of PPO
# (4 updates of 8 segments of 8 chunks, the first 2 fitting the fresh critic only). It shows that
# the job runs with a VLA end to end, not that PPO improves it: two actor updates at the default
# learning rate move the policy little, the SFT policy may well start at 0 % (it did on seed 0),
# and 5 episodes give a standard error of up to 22 points.
VLA_BUDGET = QuickstartBudget(demos=5, sft_steps=1000, eval_episodes=5, train_env_steps=1280,
                              segment_chunks=8, segments_per_update=8)  # fmt: skip
VLA_SFT_BATCH = 32  # 47-90 ms a step for pi0-tiny on this machine; the small decoder's is 256


@dataclass(frozen=True)
class QuickstartConfig:
    """The sizes of each stage of `structrl quickstart` and where it writes. A size left None is the
    policy's (`SMALL_BUDGET` for the small decoder, `VLA_BUDGET` for a VLA)."""

    task: str = "PushCube-v1"
    policy: str = SMALL_POLICY
    """transformer_flow (the small decoder on the state, sized by --model.*) or a tiny VLA:
    pi0-tiny, pi05-tiny (demos, evaluations and PPO rollouts render the base and hand cameras at
    the preset's image size; the VLM is frozen)"""
    demos: int | None = None  # None: 10 (small decoder), 5 (VLA)
    sft_steps: int | None = None  # None: 2000 (small decoder, batch 256), 1000 (VLA, batch 32)
    eval_episodes: int | None = None  # None: 50 (small decoder), 5 (VLA)
    # the SFT policy and the fine-tuned one are evaluated on the same eval_episodes seeds from here,
    # disjoint from the demos' seeds (0+) and from the training run's evaluation seeds (100000+)
    heldout_seed: int = 300_000
    videos: int = 2  # of the SFT policy's held-out evaluation
    workers: int = 2  # rollout workers (demos and PPO)
    train_env_steps: int | None = None  # None: 100000 (small decoder), 1280 (VLA); 0 skips the RL stage
    segment_chunks: int | None = None  # chunks per PPO rollout segment; None: the task preset's 32, a VLA 8
    segments_per_update: int | None = None  # segments per PPO update; None: 24 (small decoder), 8 (VLA)
    max_episode_steps: int | None = None  # of evaluations and PPO episodes; None: the task preset's
    method: str = "structrl"
    sigma: float | None = None  # the method preset's when None
    seed: int = 0  # of the demos, SFT and PPO: another seed is an independent run of the whole job
    out: str = "runs/quickstart"
    model: ModelSize = field(default_factory=ModelSize)  # the small decoder's sizes only

    def __post_init__(self) -> None:
        if self.task not in TASK_HORIZONS:
            raise ValueError(f"unknown task {self.task!r}; supported: {sorted(TASK_HORIZONS)}")
        if self.policy != SMALL_POLICY and self.policy not in QUICKSTART_VLAS:
            raise ValueError(f"--policy must be {SMALL_POLICY} or one of {', '.join(QUICKSTART_VLAS)}, "
                             f"got {self.policy!r}")  # fmt: skip
        if self.is_vla and self.model != ModelSize():
            raise ValueError(f"--model.* sizes the small decoder ({SMALL_POLICY}); --policy {self.policy} has its "
                             f"preset's sizes: leave --model.* out")  # fmt: skip
        b = self.budget
        if b.eval_episodes < 1 or b.train_env_steps < 0:
            raise ValueError("eval_episodes must be >= 1 and train_env_steps >= 0")

    @property
    def is_vla(self) -> bool:
        return self.policy != SMALL_POLICY

    @property
    def budget(self) -> QuickstartBudget:
        """Each stage's size: the fields given, the policy's budget for the rest."""
        default = VLA_BUDGET if self.is_vla else SMALL_BUDGET
        given = {f.name: getattr(self, f.name) for f in dataclasses.fields(QuickstartBudget)}
        return dataclasses.replace(default, **{k: v for k, v in given.items() if v is not None})


def _quickstart_train(cfg: QuickstartConfig, ckpt: Path, out_dir: Path) -> ppo_train.TrainConfig:
    """The PPO stage's run. Its own evaluations (seeds 100000+, for the learning curve): every 5
    updates on 10 episodes for the small decoder; for a VLA, whose rendered episodes are slow (the
    run waits for the last), at the start and the end only, on 2, and minibatches of 32 chunk
    transitions (the learner encodes each one's frames)."""
    budget = cfg.budget
    if cfg.is_vla:
        inner = dict(eval_every=100, eval_episodes=2, checkpoint_every=5, ppo=PPOConfig(minibatch=32))
    else:
        inner = dict(eval_every=5, eval_episodes=10, checkpoint_every=10)
    return ppo_train.TrainConfig(checkpoint=str(ckpt), method=cfg.method, sigma=cfg.sigma, seed=cfg.seed,
                                 total_env_steps=budget.train_env_steps, workers=cfg.workers,
                                 segment_chunks=budget.segment_chunks, segments_per_update=budget.segments_per_update,
                                 max_episode_steps=cfg.max_episode_steps, out_dir=str(out_dir), **inner)  # fmt: skip


def run_quickstart(cfg: Flags[QuickstartConfig]) -> dict:
    """The main job on embedded defaults: demos -> few-shot SFT -> evaluation -> a PPO run -> the
    fine-tuned policy evaluated on the SFT policy's seeds; with --policy pi0-tiny (or pi05-tiny) a
    tiny VLA on the base and hand cameras. A stop signal ends the stage in progress as that stage's
    own command would end, and the later stages do not run; run it again to reuse the demos and
    resume SFT and training."""
    t0 = time.perf_counter()
    out = Path(cfg.out)
    budget = cfg.budget
    cameras = QUICKSTART_CAMERAS if cfg.is_vla else ()
    image_size = VLA_PRESETS[cfg.policy]["vision"].image_size if cfg.is_vla else DemosConfig.image_size
    demo_dir = default_demo_dir(cfg.task, "pd_ee_delta_pose", budget.demos, cfg.seed, cameras=cameras,
                                image_size=image_size)  # fmt: skip
    if not (demo_dir / "manifest.json").exists():
        run_demos(DemosConfig(task=cfg.task, n=budget.demos, seed=cfg.seed, workers=cfg.workers, cameras=cameras,
                              image_size=image_size, out=str(demo_dir)))  # fmt: skip
    else:
        print(f"reusing demos in {demo_dir}")
    sft = {"policy": cfg.policy, "batch_size": VLA_SFT_BATCH} if cfg.is_vla else {"model": cfg.model}
    ckpt = run_sft(
        SFTConfig(
            demos=str(demo_dir),
            out_dir=str(out / "sft" / cfg.task),
            steps=budget.sft_steps,
            checkpoint_every=max(1, budget.sft_steps // 2),
            seed=cfg.seed,
            **sft,
        )
    )
    heldout = dict(episodes=budget.eval_episodes, seed=cfg.heldout_seed, max_episode_steps=cfg.max_episode_steps)
    report = run_eval(EvalConfig(checkpoint=str(ckpt), videos=cfg.videos, out=str(out / "eval" / f"{cfg.task}.json"),
                                 **heldout))  # fmt: skip
    if budget.train_env_steps > 0:
        summary = run_train(_quickstart_train(cfg, ckpt, out / "train"))
        run_plot(PlotConfig(runs=(summary["run_dir"],), out=str(out / "plots" / "learning_curve.png"),
                            title=f"{cfg.method} on {cfg.task}"))  # fmt: skip
        tuned = run_eval(EvalConfig(checkpoint=summary["checkpoint"], out=str(out / "eval" / f"{cfg.task}-ppo.json"),
                                    **heldout))  # fmt: skip
        report = {"sft": report, "ppo": tuned, "train": summary}
        n = budget.eval_episodes
        a, b = report["sft"]["success_at_end"], tuned["success_at_end"]
        line = (f"{cfg.task} on the same {n} held-out seeds ({cfg.heldout_seed}+): SFT {100 * a:.0f} % "
                f"(+- {100 * binomial_se(a, n):.0f}), after {summary['env_steps']} env steps of {cfg.method} PPO "
                f"{100 * b:.0f} % (+- {100 * binomial_se(b, n):.0f}); +- is the standard error")  # fmt: skip
        report["comparison"] = line
        print(line)
        print(f"training history: {summary['run_dir']}/history.jsonl, evaluations: {summary['run_dir']}/evals.jsonl, "
              f"TensorBoard: {summary['run_dir']}/tensorboard, Prometheus targets: "
              f"{summary['run_dir']}/prometheus_targets.json, Ray's metrics: "
              f"{summary['run_dir']}/ray_metrics.json")  # fmt: skip
    report["seconds"] = time.perf_counter() - t0
    (out / "quickstart.json").write_text(json.dumps(report, indent=1, default=str))
    print(f"quickstart finished in {report['seconds']:.0f} s; summary: {out / 'quickstart.json'}")
    return report


def run_import_checkpoint(cfg: Flags[ImportCheckpointConfig]) -> Path:
    """Import a pi0 / pi0.5 checkpoint written by openpi (PyTorch) or LeRobot as a StructRL checkpoint."""
    return import_peer_checkpoint(cfg)


# ---------------------------------------------------------------------------- serving and the robot side
def run_serve(cfg: Flags[ServeConfig]) -> None:
    """Serve a policy over HTTP (POST /act, POST /transitions, /metrics); follows a run's weights."""
    from services.inference.server import serve  # FastAPI and uvicorn: imported only to serve

    serve(cfg)


def run_client_demo(cfg: Flags[client_demo.ClientDemoConfig]) -> dict:
    """Drive ManiSkill episodes through a running inference server."""
    return client_demo.run_client_demo(cfg)


def run_robot_sim(cfg: Flags[robot_sim.RobotSimConfig]) -> dict:
    """A robot stand-in: ManiSkill driven only through the inference server's HTTP API."""
    return robot_sim.run_robot_sim(cfg)


def run_awac(cfg: Flags[awac_run.AWACRunConfig]) -> dict:
    """Off-policy AWAC on a robot's transitions, publishing weights for `structrl serve --run`."""
    return awac_run.run_awac(cfg)


# ---------------------------------------------------------------------------- stack
def run_stack_up(cfg: Flags[stack.StackUpConfig]) -> dict:
    """Start redis-server, the AWAC learner, the inference server following it and Prometheus; print
    their addresses, pids and command lines."""
    state = stack.up(cfg)
    print(json.dumps(state, indent=2))
    return state


def run_stack_down(cfg: Flags[stack.StackConfig]) -> dict:
    """Stop every process of the stack and check that none is left."""
    out = stack.down(cfg.dir)
    print(f"stopped: {', '.join(out['stopped']) or 'nothing was running'}")
    return out


def run_stack_status(cfg: Flags[stack.StackConfig]) -> dict:
    """Print the stack's recorded state and which of its processes still run."""
    out = stack.status(cfg.dir)
    print(json.dumps(out, indent=2))
    return out


def run_stack_restart(cfg: Flags[stack.StackRestartConfig]) -> dict:
    """Start one service again with its recorded command (stopping it first if it still runs)."""
    pid = stack.restart(cfg.dir, cfg.service)
    print(f"restarted {cfg.service}: pid {pid}")
    return {"restarted": cfg.service, "pid": pid}


# ---------------------------------------------------------------------------- the command
def app() -> SubcommandApp:
    """The subcommands, in the order `structrl --help` lists them."""
    stack_app = SubcommandApp()
    for name, fn in (("up", run_stack_up), ("down", run_stack_down), ("status", run_stack_status),
                     ("restart", run_stack_restart)):  # fmt: skip
        stack_app.command(fn, name=name)
    root = SubcommandApp()
    for name, fn in (("demos", run_demos), ("sft", run_sft), ("eval", run_eval), ("dilution", run_dilution),
                     ("train", run_train), ("sweep", run_sweep), ("plot", run_plot), ("quickstart", run_quickstart),
                     ("import-checkpoint", run_import_checkpoint),
                     ("serve", run_serve), ("client-demo", run_client_demo), ("robot-sim", run_robot_sim),
                     ("awac", run_awac)):  # fmt: skip
        root.command(fn, name=name)
    root.command(stack_app, name="stack", help="The stack's services as native processes: up, down, status, restart.")
    return root


def main(argv: Sequence[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(itertools.takewhile(lambda a: not a.startswith("-"), argv))
    with stop_on_signals() as stop:
        try:
            app().cli(prog="structrl", args=argv, description="StructRL: online RL for flow-matching robot policies.")
        except ValueError as e:
            # Configs validate in __post_init__ and inputs (demos, checkpoints) are checked when
            # they are opened, before any work: report the message, not a traceback.
            if os.environ.get("STRUCTRL_DEBUG"):
                raise
            print(f"structrl {command}: error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
        except KeyboardInterrupt as e:
            # a requested stop, and what it started is stopped: status 0. Ray re-raises a
            # handler's Stopped as a plain KeyboardInterrupt, so the signal is the one recorded.
            signum = e.signum if isinstance(e, Stopped) else stop.signum or signal.SIGINT
            print(f"structrl {command}: stopped by {signal.Signals(signum).name}", file=sys.stderr)
            raise SystemExit(0) from None


if __name__ == "__main__":
    main()


__all__ = ["app", "main"]
