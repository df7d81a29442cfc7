"""Env steps/s of `ChunkedEnv.step_chunk` (one observation a chunk) against observing after every
action (`ChunkedEnv.step` action by action, as a gym loop does), in one env and one process.

Both execute the same random chunks from the same seeds, so both run the same physics; they
differ only in how many times the observation is computed, which for RGB means rendering every
camera. Rounds of the two alternate, so both see the same machine load; the figure to read is
the per-round ratio.

With `--housing stock` the wrist-camera Panda is ManiSkill's own (its 425,160-triangle RealSense
housing) instead of the convex hull `structrl.envs.wristcam` draws.

Usage: python bench/env_chunks.py [--task PushCube-v1] [--obs-mode rgb] [--cameras base hand]
           [--housing hull|stock] [--chunk 5] [--rounds 5] [--episodes 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

from structrl.envs import ChunkedEnv, EnvSpec


def episode(env: ChunkedEnv, seed: int, chunk: int, *, per_action: bool) -> int:
    """One episode of random chunks from `seed`; the env steps it executed."""
    rng = np.random.default_rng(seed)
    env.reset(seed)
    steps = 0
    while True:
        actions = rng.uniform(-1, 1, (chunk, env.action_dim)).astype(np.float32)
        if per_action:
            for a in actions:
                _, _, term, trunc, _ = env.step(a[None])
                steps += 1
                if term[0] or trunc[0]:
                    return steps
        else:
            result = env.step_chunk(actions)
            steps += int(result.steps[0])
            if result.terminated[0] or result.truncated[0]:
                return steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PushCube-v1")
    ap.add_argument("--obs-mode", choices=("state", "rgb"), default="rgb")
    ap.add_argument("--cameras", nargs="+", default=["base", "hand"])
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--housing", choices=("hull", "stock"), default="hull", help="the wrist camera's housing mesh")
    ap.add_argument("--chunk", type=int, default=5)
    ap.add_argument("--horizon", type=int, default=50, help="env steps an episode (its time limit)")
    ap.add_argument("--episodes", type=int, default=2, help="episodes of each path per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    spec = EnvSpec(task=args.task, obs_mode=args.obs_mode, cameras=tuple(args.cameras), image_size=args.image_size,
                   max_episode_steps=args.horizon, backend="cpu", ignore_terminations=True)  # fmt: skip
    if args.housing == "stock":
        from mani_skill.agents.registration import register_agent
        from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

        from structrl.envs.wristcam import use_light_wrist_camera

        use_light_wrist_camera()  # so that make_gym_env's call changes nothing, then ManiSkill's own
        register_agent(override=True)(PandaWristCam)
    rates: dict[str, list[float]] = {"per_action": [], "per_chunk": []}
    load_start = os.getloadavg()
    with ChunkedEnv(spec) as env:
        episode(env, 0, args.chunk, per_action=False)  # warm-up: the first renders build pipelines
        for r in range(args.rounds):
            order = ("per_action", "per_chunk") if r % 2 == 0 else ("per_chunk", "per_action")
            for name in order:
                t0, steps = time.perf_counter(), 0
                for e in range(args.episodes):
                    steps += episode(env, 1000 * r + e, args.chunk, per_action=name == "per_action")
                rates[name].append(steps / (time.perf_counter() - t0))
    ratios = [c / a for a, c in zip(rates["per_action"], rates["per_chunk"], strict=True)]
    out = {
        "task": spec.task, "obs_mode": spec.obs_mode, "cameras": list(spec.cameras) if spec.obs_mode == "rgb" else [],
        "image_size": spec.image_size, "housing": args.housing, "chunk": args.chunk, "horizon": args.horizon,
        "episodes": args.episodes, "rounds": args.rounds, "cpus": os.cpu_count(),
        "load_average": [load_start, os.getloadavg()],
        "env_steps_per_s": {k: [round(x, 1) for x in v] for k, v in rates.items()},
        "median_env_steps_per_s": {k: round(statistics.median(v), 1) for k, v in rates.items()},
        "median_ratio": round(statistics.median(ratios), 2),
    }  # fmt: skip
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
