"""The GPU paths in one short run, for a machine with CUDA (none of this runs on a CPU-only box).

    python bench/gpu_check.py --checkpoint runs/sft10/PushCube-v1/checkpoints/latest [--envs 64]

1. ManiSkill GPU simulation through ChunkedEnv: N envs stepped as one batch (env steps/s), and
   a partial reset of one sub-env reproducing the state its seed gives.
2. The vectorised SegmentCollector: one segment per sub-env from one batched policy forward.
3. A PPO update on the CUDA learner (updates/s) from those segments.
Then, separately: `structrl train --sim-backend gpu --envs-per-worker N --workers 1 ...`, and
`python bench/serve_latency.py --device cuda` (issue 5's 32-client p99 target, which a CPU
cannot meet: there a batch of 32 costs ~4x one row).
Prints one JSON line per check.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--chunks", type=int, default=16)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this check is for a GPU machine")
    from structrl.agent import Agent, ExplorationSpec
    from structrl.envs import ChunkedEnv, EnvSpec
    from structrl.learners.ppo import PPOConfig, PPOLearner
    from structrl.rollout import SegmentCollector

    agent = Agent.from_checkpoint(args.checkpoint, ExplorationSpec()).eval()
    spec = EnvSpec(task=agent.policy.task, control_mode=agent.policy.control_mode, backend="gpu",
                   num_envs=args.envs, max_episode_steps=100, reward_mode="normalized_dense")  # fmt: skip
    env = ChunkedEnv(spec)
    seeds = list(range(1000, 1000 + args.envs))
    obs = env.reset(seeds)
    chunk = np.zeros((args.envs, agent.model.chunk_size, env.action_dim), np.float32)
    t0 = time.perf_counter()
    for _ in range(10):
        res = env.step_chunk(chunk)
    dt = time.perf_counter() - t0
    print(json.dumps({"check": "gpu_sim", "envs": args.envs, "env_steps_per_s": float(res.steps.sum()) * 10 / dt}))
    again = env.reset_envs([3], [seeds[3]])["state"][3]
    print(json.dumps({"check": "partial_reset", "same_state_as_full_reset": bool(np.allclose(again, obs["state"][3],
                                                                                            atol=1e-5))}))  # fmt: skip
    collector = SegmentCollector(agent, env, worker_seed=0)
    t0 = time.perf_counter()
    segs = collector.collect_all(args.chunks)
    dt = time.perf_counter() - t0
    steps = sum(s.env_steps for s in segs)
    print(json.dumps({"check": "collector", "segments": len(segs), "env_steps": steps, "env_steps_per_s": steps / dt,
                      "episodes": sum(len(s.episodes.returns) for s in segs)}))  # fmt: skip
    learner = PPOLearner(Agent.from_checkpoint(args.checkpoint, ExplorationSpec()), PPOConfig(critic_warmup_updates=0),
                         device="cuda")  # fmt: skip
    learner.update(segs)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(3):
        stats = learner.update(segs)
    torch.cuda.synchronize()
    print(json.dumps({"check": "cuda_learner", "transitions": int(stats["transitions"]),
                      "updates_per_s": 3 / (time.perf_counter() - t0), "approx_kl": stats["approx_kl"]}))  # fmt: skip
    env.close()


if __name__ == "__main__":
    main()
