"""Whole-system rollout throughput against the bare ManiSkill loop with the same policy.

bare:    one process: reset, then agent.act + env.step_chunk in a loop (the same exploration
         scheme and weights the workers use), env steps/s
system:  `structrl train` machinery (Ray actors, Redis queue, learner updates, weight
         publishing) with 1 and then 2 rollout workers; env steps/s = env steps consumed by
         the learner / wall time after the first update
Also reports learner updates/s and publish-to-rollout latency (p50/p95: time from a version's
publication until a worker acts with it, from the Redis weight-store timestamps).

Usage: python bench/train_throughput.py --checkpoint runs/sft10/PushCube-v1/checkpoints/latest
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def bare_loop(checkpoint: str, env_steps: int, segment_chunks: int) -> float:
    from services.rollout.segments import SegmentCollector
    from services.train import TrainConfig, Trainer
    from structrl.agent import Agent
    from structrl.envs import ChunkedEnv

    torch.set_num_threads(1)
    tr = Trainer(TrainConfig(checkpoint=checkpoint))
    agent = Agent.from_checkpoint(checkpoint, tr.exploration).eval()
    col = SegmentCollector(agent, ChunkedEnv(tr.train_env), worker_seed=0)
    col.collect(segment_chunks)  # warm-up
    done, t0 = 0, time.perf_counter()
    while done < env_steps:
        _, _, steps = col.collect(segment_chunks)
        done += steps
    return done / (time.perf_counter() - t0)


def system(checkpoint: str, workers: int, iterations: int, segment_chunks: int) -> dict:
    from services.train import TrainConfig, Trainer

    cfg = TrainConfig(checkpoint=checkpoint, workers=workers, segment_chunks=segment_chunks,
                      segments_per_update=2 * workers, max_iterations=iterations + 1, eval_every=10**6,
                      checkpoint_every=10**6, out_dir="/tmp/structrl-bench", run_id=f"bench-w{workers}",
                      tensorboard=False)  # fmt: skip
    trainer = Trainer(cfg, log=lambda *_: None)
    try:
        trainer.start()
        first = trainer.iterate()  # excludes actor start-up
        t0 = time.perf_counter()
        stats = [trainer.iterate() for _ in range(iterations)]
        wall = time.perf_counter() - t0
        steps = stats[-1]["env_steps"] - first["env_steps"]
        import ray

        state = ray.get(trainer.run.learner.state.remote())
        return {"workers": workers, "env_steps": steps, "seconds": round(wall, 2),
                "env_steps_per_s": round(steps / wall, 1), "updates_per_s": round(iterations / wall, 3),
                "update_seconds_mean": round(float(np.mean([s["update_seconds"] for s in stats])), 3),
                "staleness_mean": round(float(np.mean([s["staleness"] for s in stats])), 3),
                "publish_to_rollout_p50_s": state["weight_latency_p50"],
                "publish_to_rollout_p95_s": state["weight_latency_p95"],
                "latency_samples": state["weight_latency_count"]}  # fmt: skip
    finally:
        trainer.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--segment-chunks", type=int, default=16)
    args = ap.parse_args()
    bare = bare_loop(args.checkpoint, 3000, args.segment_chunks)
    out = {"bare_env_steps_per_s": round(bare, 1)}
    for w in (1, 2):
        out[f"system_{w}"] = system(args.checkpoint, w, args.iterations, args.segment_chunks)
    out["overhead_1_worker"] = round(1 - out["system_1"]["env_steps_per_s"] / bare, 3)
    out["scaling_2_over_1"] = round(out["system_2"]["env_steps_per_s"] / out["system_1"]["env_steps_per_s"], 3)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
