"""The `structrl` command: the composition root that wires config to objects.

Subcommands: demos, sft, eval, quickstart. Each validates its arguments before any work
starts and reports progress on the terminal; results go to files whose paths it prints.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from structrl.data.demos import DemoConfig
from structrl.envs.maniskill import TASK_HORIZONS
from structrl.sft import ModelSize, SFTConfig


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, dynamic_ncols=True, file=sys.stderr)


def default_demo_dir(
    task: str, control_mode: str, num: int, seed: int, source: str = "planner", action_noise: float = 0.0
) -> Path:
    """data/demos/<task>/<mode>-n<N>-seed<S>, with "-corrector" (and "-noise<s>") after the mode
    for the scripted corrector's."""
    tag = "" if source == "planner" else f"-{source}"
    tag += f"-noise{action_noise:g}" if action_noise > 0 else ""
    return Path("data/demos") / task / f"{control_mode}{tag}-n{num}-seed{seed}"


# ---------------------------------------------------------------------------- demos
@dataclass(frozen=True)
class DemosCmd:
    """Generate successful demonstrations from ManiSkill's motion-planning solutions (or, for
    PlugCharger-v1's in-hand start, from its scripted corrector)."""

    task: str = "PushCube-v1"
    n: int = 10
    seed: int = 0
    control_mode: str = "pd_ee_delta_pose"
    workers: int = 1
    source: str = "auto"  # planner | corrector | auto (the corrector for in-hand starts)
    action_noise: float = 0.0  # corrector only: executed pos/rot actions get this noise, labels do not (DART)
    out: str | None = None  # default: data/demos/<task>/<mode>[-corrector]-n<N>-seed<S>


def run_demos(cmd: DemosCmd) -> Path:
    from structrl.data.demos import generate_demos

    cfg = DemoConfig(task=cmd.task, num_demos=cmd.n, seed=cmd.seed, control_mode=cmd.control_mode,
                     workers=cmd.workers, source=cmd.source, action_noise=cmd.action_noise)  # fmt: skip
    out = Path(cmd.out) if cmd.out else default_demo_dir(cmd.task, cmd.control_mode, cmd.n, cmd.seed,
                                                         cfg.resolved_source, cfg.action_noise)  # fmt: skip
    bar = _progress(cmd.n, f"demos {cmd.task}")

    def on_progress(ok: int, attempts: int) -> None:
        bar.n = ok
        bar.set_postfix(attempts=attempts, success_rate=f"{ok / attempts:.2f}")
        bar.refresh()

    try:
        path = generate_demos(cfg, out, on_progress=on_progress)
    finally:
        bar.close()
    manifest = json.loads((path / "manifest.json").read_text())
    print(
        f"wrote {manifest['num_demos']} demos ({manifest['demos_per_second']:.2f}/s, "
        f"lengths {min(manifest['lengths'])}-{max(manifest['lengths'])}) to {path}"
    )
    return path


# ---------------------------------------------------------------------------- sft
def run_sft(cfg: SFTConfig) -> Path:
    from structrl.sft import train_sft

    bar = _progress(cfg.steps, "sft")
    started = False

    def on_step(p) -> None:
        nonlocal started
        if not started:
            bar.n = p.step - 1
            started = True
        bar.update(1)
        if p.step % 20 == 0:
            bar.set_postfix(loss=f"{p.loss:.4f}", lr=f"{p.lr:.1e}")

    try:
        path = train_sft(cfg, on_step=on_step)
    finally:
        bar.close()
    print(f"checkpoint: {path}")
    return path


# ---------------------------------------------------------------------------- eval
@dataclass(frozen=True)
class EvalCmd:
    """Evaluate a checkpoint's deterministic policy on N fixed seeds."""

    checkpoint: str
    episodes: int = 50
    seed: int = 100_000  # evaluation seeds are seed, seed+1, ... (disjoint from demo seeds)
    videos: int = 0
    out: str | None = None  # JSON report path; default: <checkpoint>/eval.json
    max_episode_steps: int | None = None
    denoise_steps: int | None = None  # override the checkpoint's T (the ODE is valid at any T)
    execute_steps: int | None = None  # receding horizon: run only the first k actions of each chunk
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"--execute-steps must be >= 1, got {self.execute_steps}")


def run_eval(cmd: EvalCmd) -> dict:
    from structrl.checkpoint import load_checkpoint
    from structrl.envs.maniskill import EnvSpec
    from structrl.evaluation import evaluate
    from structrl.policy import FlowPolicy

    ckpt = load_checkpoint(cmd.checkpoint)
    policy = FlowPolicy.from_checkpoint(ckpt, device=cmd.device)
    if cmd.denoise_steps is not None:
        policy.config = dataclasses.replace(policy.config, denoise_steps=cmd.denoise_steps)
    spec = EnvSpec(
        task=policy.config.task,
        control_mode=policy.config.control_mode,
        max_episode_steps=cmd.max_episode_steps,
        backend="cpu",
    )
    out = Path(cmd.out) if cmd.out else Path(ckpt.path) / "eval.json"
    bar = _progress(cmd.episodes, f"eval {spec.task}")
    wins = 0

    def on_episode(r) -> None:
        nonlocal wins
        wins += r.success_at_end
        bar.update(1)
        bar.set_postfix(success=f"{wins / bar.n:.2f}")

    try:
        k = cmd.execute_steps
        report = evaluate(
            lambda obs, gen: policy.act(obs, generator=gen)[:, :k],
            spec,
            [cmd.seed + i for i in range(cmd.episodes)],
            video_dir=out.parent / "videos",
            num_videos=cmd.videos,
            on_episode=on_episode,
        )
    finally:
        bar.close()
    result = report.to_dict()
    result["checkpoint"] = str(ckpt.path)
    result["execute_steps"] = cmd.execute_steps
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(
        f"{spec.task}: success at end {report.success_at_end:.1%}, success once {report.success_once:.1%} "
        f"over {report.num_episodes} episodes ({report.env_steps_per_second:.0f} env steps/s); report: {out}"
    )
    for v in report.videos:
        print(f"video: {v}")
    return result


# ---------------------------------------------------------------------------- dilution
@dataclass(frozen=True)
class DilutionCmd:
    """The structured-noise dilution study on an SFT checkpoint (paper Tables A2/A3)."""

    checkpoint: str
    num_obs: int = 16
    num_samples: int = 256
    sigmas: tuple[float, ...] = (0.2, 0.5)
    rhos: tuple[float, ...] = (0.0, 0.3, 0.7, 0.95)
    inchain_step: int | None = None  # Euler index of the in-chain injection; default T // 2
    estimator: str = "fluctuation"  # or "sequence" (per-sequence sample ACF)
    seed: int = 0
    out: str | None = None  # directory; default: <checkpoint>/dilution


def run_dilution_cmd(cmd: DilutionCmd) -> dict:
    from structrl.checkpoint import load_checkpoint
    from structrl.dilution import DilutionConfig, collect_observations, format_tables, plot, run_dilution
    from structrl.envs.maniskill import EnvSpec
    from structrl.policy import FlowPolicy

    cfg = DilutionConfig(num_samples=cmd.num_samples, num_obs=cmd.num_obs, sigmas=cmd.sigmas, rhos=cmd.rhos,
                         inchain_step=cmd.inchain_step, estimator=cmd.estimator, seed=cmd.seed)  # fmt: skip
    ckpt = load_checkpoint(cmd.checkpoint)
    policy = FlowPolicy.from_checkpoint(ckpt)
    spec = EnvSpec(task=policy.config.task, control_mode=policy.config.control_mode, backend="cpu")
    obs = collect_observations(policy, spec, cfg.num_obs, seed=100_000 + cmd.seed)
    results = run_dilution(policy.model, policy.observation(obs), policy.config.denoise_steps, cfg)
    results["checkpoint"] = str(ckpt.path)
    results["task"] = spec.task
    out = Path(cmd.out) if cmd.out else Path(ckpt.path) / "dilution"
    out.mkdir(parents=True, exist_ok=True)
    (out / "dilution.json").write_text(json.dumps(results, indent=2))
    plot(results, out / "dilution.png")
    print(f"{spec.task}, checkpoint {ckpt.path}")
    print(format_tables(results))
    print(f"results: {out / 'dilution.json'}; figure: {out / 'dilution.png'}")
    return results


# ---------------------------------------------------------------------------- train / plot
def run_train(cfg) -> dict:
    """PPO fine-tuning of an SFT checkpoint on ManiSkill with Ray rollout actors and Redis."""
    from services.train import train

    summary = train(cfg)
    print(f"finished {summary['run_id']}: {summary['env_steps']} env steps, final eval success "
          f"{summary['final_eval_success']:.2f}; run directory {summary['run_dir']}")  # fmt: skip
    return summary


@dataclass(frozen=True)
class PlotCmd:
    """Learning curves (success against env steps, mean and spread over seeds) of runs in one PNG."""

    runs: tuple[str, ...]  # run directories (runs/train/<run_id>)
    out: str = "runs/plots/learning_curves.png"
    title: str = ""


def run_plot(cmd: PlotCmd) -> dict:
    from services.plot import plot_runs

    summary = plot_runs([Path(r) for r in cmd.runs], Path(cmd.out), title=cmd.title)
    for m, s in summary.items():
        print(f"{m:22s} seeds {s['seeds']}  final success mean {s['final_mean']:.2f} "
              f"[{s['final_min']:.2f}, {s['final_max']:.2f}]")  # fmt: skip
    print(f"plot: {cmd.out}")
    return summary


# ---------------------------------------------------------------------------- quickstart
@dataclass(frozen=True)
class QuickstartCmd:
    """The main job on embedded defaults: demos -> few-shot SFT -> evaluation -> a short PPO run."""

    task: str = "PushCube-v1"
    demos: int = 10
    sft_steps: int = 2000
    eval_episodes: int = 50
    videos: int = 2
    workers: int = 2
    train_env_steps: int = 6000  # 0 skips the RL stage
    method: str = "structrl"
    out: str = "runs/quickstart"
    model: ModelSize = field(default_factory=ModelSize)


def run_quickstart(cmd: QuickstartCmd) -> dict:
    if cmd.task not in TASK_HORIZONS:
        raise SystemExit(f"unknown task {cmd.task!r}; supported: {sorted(TASK_HORIZONS)}")
    t0 = time.perf_counter()
    out = Path(cmd.out)
    demo_dir = default_demo_dir(cmd.task, "pd_ee_delta_pose", cmd.demos, 0)
    if not (demo_dir / "manifest.json").exists():
        run_demos(DemosCmd(task=cmd.task, n=cmd.demos, workers=cmd.workers, out=str(demo_dir)))
    else:
        print(f"reusing demos in {demo_dir}")
    ckpt = run_sft(
        SFTConfig(
            demos=str(demo_dir),
            out_dir=str(out / "sft" / cmd.task),
            steps=cmd.sft_steps,
            checkpoint_every=max(1, cmd.sft_steps // 2),
            model=cmd.model,
        )
    )
    report = run_eval(
        EvalCmd(
            checkpoint=str(ckpt),
            episodes=cmd.eval_episodes,
            videos=cmd.videos,
            out=str(out / "eval" / f"{cmd.task}.json"),
        )
    )
    if cmd.train_env_steps > 0:
        from services.train import TrainConfig

        # a short demonstration run: smaller updates than the default, so a few happen
        summary = run_train(TrainConfig(checkpoint=str(ckpt), method=cmd.method, total_env_steps=cmd.train_env_steps,
                                        segments_per_update=8, eval_every=5, eval_episodes=10, checkpoint_every=10,
                                        out_dir=str(out / "train")))  # fmt: skip
        run_plot(PlotCmd(runs=(summary["run_dir"],), out=str(out / "plots" / "learning_curve.png"),
                         title=f"{cmd.method} on {cmd.task}"))  # fmt: skip
        report["train"] = summary
        print(f"training history: {summary['run_dir']}/history.jsonl, evaluations: {summary['run_dir']}/evals.jsonl, "
              f"TensorBoard: {summary['run_dir']}/tensorboard, Prometheus targets: "
              f"{summary['run_dir']}/prometheus_targets.json")  # fmt: skip
    print(f"quickstart finished in {time.perf_counter() - t0:.0f} s")
    return report


def run_serve(cfg) -> None:
    """Serve a policy over HTTP (POST /act, POST /transitions, /metrics); follows a run's weights."""
    from services.inference.server import serve

    serve(cfg)


def run_client_demo_cmd(cmd) -> dict:
    """Drive ManiSkill episodes through a running inference server."""
    from services.client_demo import run_client_demo

    return run_client_demo(cmd)


def run_robot_sim_cmd(cmd) -> dict:
    """A robot stand-in: ManiSkill driven only through the inference server's HTTP API."""
    from services.robot_sim import run_robot_sim

    return run_robot_sim(cmd)


def run_awac_cmd(cmd) -> dict:
    """Off-policy AWAC on a robot's transitions, publishing weights for `structrl serve --run`."""
    from services.awac_run import run_awac

    return run_awac(cmd)


def run_stack_cmd(cmd) -> dict:
    """The stack's services as native processes: `structrl stack up|down|status`."""
    from services.stack import run_stack

    return run_stack(cmd)


# Configs whose import pulls in Ray, Redis or FastAPI are named here and imported on demand.
LAZY_CONFIGS = {
    "train": ("services.train", "TrainConfig"),
    "serve": ("services.inference.server", "ServeConfig"),
    "client-demo": ("services.client_demo", "ClientDemoCmd"),
    "robot-sim": ("services.robot_sim", "RobotSimCmd"),
    "awac": ("services.awac_run", "AWACCmd"),
    "stack": ("services.stack", "StackCmd"),
}

COMMANDS = {
    "demos": (DemosCmd, run_demos),
    "sft": (SFTConfig, run_sft),
    "eval": (EvalCmd, run_eval),
    "dilution": (DilutionCmd, run_dilution_cmd),
    "train": (None, run_train),
    "plot": (PlotCmd, run_plot),
    "quickstart": (QuickstartCmd, run_quickstart),
    "serve": (None, run_serve),
    "client-demo": (None, run_client_demo_cmd),
    "robot-sim": (None, run_robot_sim_cmd),
    "awac": (None, run_awac_cmd),
    "stack": (None, run_stack_cmd),
}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        names = ", ".join(COMMANDS)
        if argv and argv[0] not in ("-h", "--help"):
            import difflib

            close = difflib.get_close_matches(argv[0], COMMANDS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            print(f"structrl: unknown command {argv[0]!r}{hint}; commands: {names}", file=sys.stderr)
            raise SystemExit(2)
        print(f"usage: structrl {{{names}}} [--help] [options]")
        for name, (cls, fn) in COMMANDS.items():
            doc = (cls or fn).__doc__ or ""
            print(f"  {name:12s} {doc.strip().splitlines()[0] if doc.strip() else ''}")
        return
    cls, fn = COMMANDS[argv[0]]
    if cls is None:
        import importlib

        module, name = LAZY_CONFIGS[argv[0]]
        cls = getattr(importlib.import_module(module), name)
    try:
        fn(tyro.cli(cls, args=argv[1:], prog=f"structrl {argv[0]}"))
    except ValueError as e:
        # Configs validate in __post_init__ and inputs (demos, checkpoints) are checked when
        # they are opened, before any work: report the message, not a traceback.
        if os.environ.get("STRUCTRL_DEBUG"):
            raise
        print(f"structrl {argv[0]}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()


__all__ = ["main"]
