"""Evaluation-loop throughput against the bare ManiSkill loop on the same core.

bare:   env.step_chunk(fixed chunk) only (no policy)
eval:   structrl.evaluation.evaluate with the checkpoint's policy called once per chunk

Usage: python bench/eval_throughput.py --checkpoint runs/.../checkpoints/latest [--episodes 10]
Prints env steps/s for both and their ratio.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from structrl.envs import ChunkedEnv, EnvSpec
from structrl.evaluation import evaluate
from structrl.policy import FlowPolicy


def bare_loop(spec: EnvSpec, seeds: list[int], chunk: np.ndarray) -> float:
    steps = 0
    with ChunkedEnv(spec) as env:
        start = time.perf_counter()
        for s in seeds:
            env.reset(s)
            while True:
                res = env.step_chunk(chunk)
                steps += int(res.steps[0])
                if res.done[0]:
                    break
        return steps / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = FlowPolicy.from_checkpoint(args.checkpoint)
    spec = EnvSpec(task=policy.config.task, control_mode=policy.config.control_mode, backend="cpu")
    seeds = list(range(200_000, 200_000 + args.episodes))
    # the bare loop runs full-length episodes with an idle chunk; the eval loop runs the policy
    # (episodes end early on success), so compare steps per second, not wall time
    chunk = np.zeros((policy.model.chunk_size, policy.model.action_dim), np.float32)
    bare = bare_loop(spec, seeds, chunk)
    report = evaluate(lambda obs, gen: policy.act(obs, generator=gen), spec, seeds)
    out = {
        "task": spec.task,
        "episodes": args.episodes,
        "torch_threads": args.threads,
        "bare_env_steps_per_s": round(bare, 1),
        "eval_env_steps_per_s": round(report.env_steps_per_second, 1),
        "ratio": round(report.env_steps_per_second / bare, 3),
        "policy_ms_per_chunk": round(
            1e3 * report.policy_seconds / max(1, report.env_steps / policy.model.chunk_size), 2
        ),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
