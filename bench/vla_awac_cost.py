"""Cost of an AWAC update with a VLA, with and without the cache of the frozen VLM's pooled features.

1. SFT of --policy for one step on two synthetic demos (tests/vla_demos.py's layout) at --image-size
   with --cameras: a policy with the preset's shapes, not a good one.
2. A pool of --pool replay rows (random frames of both observations, the task's instruction), from
   which each update draws --batch rows with repeats, as the replay's uniform draws do, keyed by
   row (`Draw.keys`).
3. `AWACLearner.update` timed --updates times after --warmup updates per setting, critic-only
   (the warm-up phase) and critic + actor, the cache off (`feature_cache_bytes=0`) and on, the
   settings interleaved update by update so that both see the same load; the cached learner starts
   cold, so its first draws encode and later ones mostly hit. Prints the median ms per update and
   the cache's hit rate.

Usage: OMP_NUM_THREADS=1 python bench/vla_awac_cost.py [--policy pi0-tiny] [--cameras base hand]
       [--image-size 64] [--pool 512] [--batch 32] [--warmup 16] [--updates 40] [--out DIR] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _pool(rng: np.random.Generator, n: int, *, state_dim: int, cameras, size: int, chunk: int, action_dim: int,
          prompt: str) -> dict:  # fmt: skip
    from structrl.transitions import image_field, pack_prompts

    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    out = {"obs_state": f32(n, state_dim), "next_obs_state": f32(n, state_dim),
           "action": 0.3 * f32(n, chunk, action_dim), "rewards": (rng.random((n, chunk)) < 0.1).astype(np.float32),
           "steps": np.full(n, chunk),
           "done": rng.random(n) < 0.05, "latent": f32(n, chunk, action_dim), "has_latent": np.ones(n, bool),
           **pack_prompts([prompt] * n)}  # fmt: skip
    for c in cameras:
        for nxt in (False, True):
            out[image_field(c, next_obs=nxt)] = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    return out


def main() -> None:
    from vla_ppo_cost import add_policy_args, one_step_checkpoint  # the bench beside this one

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_policy_args(p)
    p.add_argument("--pool", type=int, default=512)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--warmup", type=int, default=16)
    p.add_argument("--updates", type=int, default=40)
    p.add_argument("--out", default="/tmp/vla_awac_cost")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    import torch

    from structrl.agent import ExplorationSpec
    from structrl.envs.instructions import TASK_INSTRUCTIONS
    from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    cameras = tuple(args.cameras)
    ckpt = one_step_checkpoint(args, Path(args.out))
    rng = np.random.default_rng(0)
    learners = {}
    for cached in (False, True):
        agent = t1_agent(str(ckpt), ExplorationSpec("structrl", 0.1))
        cfg = AWACUpdateConfig(feature_cache_bytes=(1 << 30) if cached else 0)
        learners[cached] = AWACLearner(agent, cfg, seed=0)
    model = learners[True].agent.model
    chunk, action_dim = model.chunk_size, model.action_dim
    pool = _pool(rng, args.pool, state_dim=args.state_dim, cameras=cameras, size=args.image_size, chunk=chunk,
                 action_dim=action_dim, prompt=TASK_INSTRUCTIONS[args.task])  # fmt: skip

    results: dict = {}
    for actor in (False, True):
        times: dict[bool, list[float]] = {False: [], True: []}
        for step in range(args.warmup + args.updates):
            keys = rng.integers(0, args.pool, args.batch)
            batch = {k: v[keys] for k, v in pool.items()}
            for cached, learner in learners.items():
                t0 = time.perf_counter()
                learner.update(batch, actor=actor)
                if step >= args.warmup:
                    times[cached].append(time.perf_counter() - t0)
        phase = "critic_actor" if actor else "critic_only"
        results[phase] = {("cached" if c else "uncached"): round(1e3 * statistics.median(t), 2)
                          for c, t in times.items()}  # fmt: skip
        results[phase]["speedup"] = round(results[phase]["uncached"] / results[phase]["cached"], 3)
    cache = learners[True].feature_cache
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = {
        "date": time.strftime("%Y-%m-%d"), "commit": commit, "machine": platform.processor() or platform.machine(),
        "command": "python bench/vla_awac_cost.py " + " ".join(sys.argv[1:]), "policy": args.policy,
        "cameras": list(cameras), "image_size": args.image_size, "pool": args.pool, "batch": args.batch,
        "updates": args.updates, "torch_threads": torch.get_num_threads(), "ms_per_update": results,
        "cache": {"entries": len(cache), "bytes": cache.nbytes,
                  "hit_rate": round(cache.hits / max(1, cache.hits + cache.misses), 3)},
        "loadavg": os.getloadavg(),
    }  # fmt: skip
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
