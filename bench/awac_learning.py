"""StructRL-AWAC against Gaussian-AWAC on the native stack (issue 6's learning target).

One run: `structrl stack up` (redis-server, the AWAC learner, the inference server following
it), then `structrl robot-sim` drives episodes through the HTTP API as fast as the machine
allows, with the scripted operator taking over at `--intervention-rate`. Every
`--snapshot-every-s` seconds the newest published weights are copied out of Redis with the wall
time and the env steps robot-sim has executed so far. After the budget the stack goes down and
every snapshot is evaluated deterministically on fixed seeds (T = 1, as served), so evaluation
does not take CPU from the run it measures.

    python bench/awac_learning.py --checkpoint runs/sft10/PickCube-v1-c10/checkpoints/latest \
        --method structrl --seed 0 --minutes 12 --out runs/awac_learning
    python bench/awac_learning.py --summarize runs/awac_learning [--plot curves.png]

Prints one JSON line per snapshot and writes <out>/<method>-s<seed>/curve.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STRUCTRL = [sys.executable, "-m", "services.cli"]


def _stack(action: str, run_dir: Path, *extra: str) -> None:
    subprocess.run([*STRUCTRL, "stack", action, "--dir", str(run_dir), *extra], check=True, cwd=ROOT)


class RobotSimProgress:
    """robot-sim's per-episode lines -> cumulative env steps and successes, with wall times."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.steps = 0
        self.episodes = 0
        self.successes = 0
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if not line.startswith("episode seed"):
                continue
            # "episode seed S: success True, N steps[, safety stop]"
            success = "success True" in line
            steps = int(line.split(",")[1].split()[0])
            with self.lock:
                self.steps += steps
                self.episodes += 1
                self.successes += success

    def snapshot(self) -> dict:
        with self.lock:
            return {"env_steps": self.steps, "episodes": self.episodes, "robot_successes": self.successes}


def run_name(args) -> str:
    """<method>-s<seed>, with -bf16 for a bfloat16 critic."""
    return f"{args.method}-s{args.seed}" + ("-bf16" if args.critic_precision == "bfloat16" else "")


def run(args) -> Path:
    from safetensors.torch import save_file

    from services.store import WeightStore, connect

    name = run_name(args)
    run_dir = Path(args.out).resolve() / name
    snaps = run_dir / "snapshots"
    snaps.mkdir(parents=True, exist_ok=True)
    _stack("up", run_dir, "--checkpoint", str(Path(args.checkpoint).resolve()), "--run", "robot",
           "--method", args.method, "--sigma", str(args.sigma), "--utd", str(args.utd), "--no-prometheus",
           "--critic-precision", args.critic_precision,
           *(["--actor-lr", str(args.actor_lr)] if args.actor_lr is not None else []))  # fmt: skip
    state = json.loads((run_dir / "stack.json").read_text())
    url, redis_url = state["inference_url"], state["redis_url"]
    weights = WeightStore(connect(redis_url), "robot")
    sim = subprocess.Popen(
        [*STRUCTRL, "robot-sim", "--url", url, "--episodes", "1000000", "--control-hz", "0",
         "--intervention-rate", str(args.intervention_rate), "--seed", str(args.seed * 1_000_000),
         "--run-name", name],
        cwd=ROOT, stdout=subprocess.PIPE, text=True, bufsize=1,
    )  # fmt: skip
    progress = RobotSimProgress(sim)
    curve = []
    t0 = time.monotonic()
    try:
        while True:
            elapsed = time.monotonic() - t0
            version, tensors, _ = weights.load()
            path = snaps / f"t{int(elapsed):05d}-v{version}.safetensors"
            save_file({k: v.contiguous() for k, v in tensors.items()}, str(path))
            curve.append({"wall_s": round(elapsed, 1), "version": version, "weights": path.name,
                          **progress.snapshot()})  # fmt: skip
            print(json.dumps(curve[-1]), flush=True)
            if elapsed >= args.minutes * 60 or sim.poll() is not None:
                break
            time.sleep(min(args.snapshot_every_s, max(1.0, args.minutes * 60 - elapsed)))
    finally:
        sim.terminate()
        sim.wait(30)
        _stack("down", run_dir)
    (run_dir / "curve.json").write_text(json.dumps({"config": vars(args), "curve": curve}, indent=2))
    return run_dir


def evaluate_snapshots(run_dir: Path, checkpoint: str, method: str, sigma: float, episodes: int, seed: int) -> None:
    from safetensors.torch import load_file

    from structrl.agent import ExplorationSpec
    from structrl.envs.maniskill import EnvSpec
    from structrl.evaluation import evaluate
    from structrl.learners.awac import t1_agent

    data = json.loads((run_dir / "curve.json").read_text())
    agent = t1_agent(checkpoint, ExplorationSpec(method, sigma)).eval()
    spec = EnvSpec(task=agent.policy.task, control_mode=agent.policy.control_mode, backend="cpu")
    seeds = [seed + i for i in range(episodes)]
    for point in data["curve"]:
        if "success_at_end" in point:
            continue
        agent.load_tensors(load_file(str(run_dir / "snapshots" / point["weights"])))
        report = evaluate(lambda obs, gen: agent.act(obs, generator=gen, explore=False)[0], spec, seeds)
        point.update(success_at_end=report.success_at_end, success_once=report.success_once)
        print(json.dumps(point), flush=True)
        (run_dir / "curve.json").write_text(json.dumps(data, indent=2))


def _first(points: list[dict], threshold: float, key: str):
    return next((p[key] for p in points if p["success_at_end"] >= threshold), None)


def summarize(out: Path) -> None:
    for d in sorted(p for p in out.iterdir() if (p / "curve.json").exists()):
        curve = json.loads((d / "curve.json").read_text())["curve"]
        ev = [p for p in curve if "success_at_end" in p]
        if not ev:
            continue
        last = ev[-1]
        print(json.dumps({
            "run": d.name, "initial": ev[0]["success_at_end"], "final": last["success_at_end"],
            "best": max(p["success_at_end"] for p in ev), "wall_s": last["wall_s"], "env_steps": last["env_steps"],
            "version": last["version"],
            "robot_episodes": last["episodes"],
            "robot_success_rate": last["robot_successes"] / max(1, last["episodes"]),
            **{f"{k}_to_{th}": _first(ev, th, k) for th in (0.5, 0.8) for k in ("wall_s", "env_steps")},
        }))  # fmt: skip


def plot(out: Path, png: Path) -> None:
    """Success at end against wall-clock minutes, one line per run (colour: method)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = {"structrl": "tab:blue", "gaussian": "tab:orange"}
    for d in sorted(p for p in out.iterdir() if (p / "curve.json").exists()):
        data = json.loads((d / "curve.json").read_text())
        ev = [p for p in data["curve"] if "success_at_end" in p]
        if ev:
            method, seed = data["config"]["method"], data["config"]["seed"]
            bf16 = data["config"].get("critic_precision") == "bfloat16"
            ax.plot([p["wall_s"] / 60 for p in ev], [p["success_at_end"] for p in ev], marker="s" if bf16 else "o",
                    color=colours.get(method), linestyle=("-", "--", ":")[seed % 3],
                    label=f"{method} s{seed}" + (" (bf16 critic)" if bf16 else ""))  # fmt: skip
    ax.set(xlabel="wall-clock minutes", ylabel="success at end (deterministic, T = 1)", ylim=(-0.02, 1.02))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint")
    ap.add_argument("--method", default="structrl", choices=["structrl", "gaussian"])
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=12.0)
    ap.add_argument("--snapshot-every-s", type=float, default=120.0)
    ap.add_argument("--intervention-rate", type=float, default=0.1)
    ap.add_argument("--utd", type=float, default=1.0)
    ap.add_argument("--actor-lr", type=float, default=None, help="default: the learner's")
    ap.add_argument("--critic-precision", choices=["float32", "bfloat16"], default="float32",
                    help="the learner's critic products (structrl awac --critic-precision)")
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=100_000)
    ap.add_argument("--out", default="runs/awac_learning")
    ap.add_argument("--evaluate-only", action="store_true", help="evaluate the snapshots of an existing run")
    ap.add_argument("--summarize", metavar="OUT", help="print one summary line per run under OUT")
    ap.add_argument("--plot", metavar="PNG", help="with --summarize: the runs' curves in one PNG")
    args = ap.parse_args()
    if args.summarize:
        summarize(Path(args.summarize))
        if args.plot:
            plot(Path(args.summarize), Path(args.plot))
        return
    if not args.checkpoint:
        ap.error("--checkpoint is required")
    run_dir = Path(args.out).resolve() / run_name(args)
    if not args.evaluate_only:
        run_dir = run(args)
    evaluate_snapshots(run_dir, args.checkpoint, args.method, args.sigma, args.eval_episodes, args.eval_seed)


if __name__ == "__main__":
    main()
