"""Evaluation-loop throughput against the bare ManiSkill loop, in one process.

eval:  structrl.evaluation.run_episode with the checkpoint's policy called once per chunk
bare:  the same episode again (same seed, the chunks the policy chose, replayed without it),
       so both loops run the same physics; the difference is the policy and the loop around it
Episodes of the two alternate in one env, so both see the same machine load.

Usage: python bench/eval_throughput.py --checkpoint runs/.../checkpoints/latest [--episodes 10]
Prints env steps/s for both, their ratio and the policy's share of the eval loop.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from structrl.envs import ChunkedEnv, EnvSpec
from structrl.evaluation import run_episode
from structrl.policy import FlowPolicy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = FlowPolicy.from_checkpoint(args.checkpoint)
    spec = EnvSpec(task=policy.config.task, control_mode=policy.config.control_mode, backend="cpu")
    bare_steps = bare_s = eval_steps = eval_s = policy_s = 0.0
    with ChunkedEnv(spec) as env:
        for i in range(args.episodes):
            seed = 200_000 + i
            chunks: list[np.ndarray] = []

            def act(obs, gen, chunks=chunks):
                chunks.append(policy.act(obs, generator=gen))
                return chunks[-1]

            t0 = time.perf_counter()
            res, p = run_episode(env, act, seed)
            eval_s += time.perf_counter() - t0
            eval_steps += res.steps
            policy_s += p
            replay = iter(chunks)
            t0 = time.perf_counter()
            res, _ = run_episode(env, lambda obs, gen, replay=replay: next(replay), seed)
            bare_s += time.perf_counter() - t0
            bare_steps += res.steps
    bare, ev = bare_steps / bare_s, eval_steps / eval_s
    print(json.dumps({
        "task": spec.task, "episodes": args.episodes, "torch_threads": args.threads,
        "bare_env_steps_per_s": round(bare, 1), "eval_env_steps_per_s": round(ev, 1), "ratio": round(ev / bare, 3),
        "policy_share_of_eval_time": round(policy_s / eval_s, 3),
        "policy_ms_per_chunk": round(1e3 * policy_s / (eval_steps / policy.model.chunk_size), 2),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
