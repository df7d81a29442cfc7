"""AWAC learner throughput and replay sampling latency, against a real redis-server.

  sampling   MixedSampler.sample(256) from an online and a demo buffer (50/50) holding
             `--transitions` PickCube-sized chunk transitions: p50 / p99 latency
  critic     critic updates/s on such minibatches (observation features computed once per
             minibatch with the flow encoder, no gradient: the cached-feature path), and
             critic + actor updates/s after warm-up

Usage: python bench/awac_throughput.py [--checkpoint DIR] [--transitions 20000] [--updates 200]
Without --checkpoint a random policy of the default SFT size with PickCube-v1's shapes is used.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

S, C, D = 42, 5, 7


def _checkpoint(out: Path) -> str:
    import torch

    from structrl.checkpoint import PolicyConfig, save_checkpoint
    from structrl.data.normalize import NormStats
    from structrl.envs.groups import CONTROL_MODE_GROUPS
    from structrl.models.state_flow import FlowModelConfig, TransformerFlow

    torch.manual_seed(0)
    cfg = FlowModelConfig(
        state_dim=S, action_dim=D, chunk_size=C, groups=CONTROL_MODE_GROUPS["pd_ee_delta_pose"].to_dict()
    )
    stats = NormStats(np.zeros(S), np.ones(S), np.zeros(D), np.ones(D))
    return str(save_checkpoint(out / "sft", model=TransformerFlow(cfg), stats=stats, step=0,
                               policy=PolicyConfig("PickCube-v1", "pd_ee_delta_pose")))  # fmt: skip


def _rows(rng, n: int) -> dict[str, np.ndarray]:
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {"obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": f32(n, C, D), "rewards": f32(n, C),
            "steps": np.full(n, C, np.int32), "done": rng.random(n) < 0.05, "truncated": np.zeros(n, bool),
            "intervention": rng.random(n) < 0.2, "latent": f32(n, C, D), "latent_index": np.zeros(n, np.int64),
            "has_latent": np.ones(n, bool), "policy_version": np.ones(n, np.int64)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint")
    ap.add_argument("--transitions", type=int, default=20_000)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    from services.process import init_process
    from services.store import MixedSampler, ReplayBuffer, connect, local_redis_server
    from structrl.agent import ExplorationSpec
    from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent

    init_process(torch_threads=args.threads)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp, local_redis_server() as url:
        client = connect(url)
        online = ReplayBuffer(client, "b-online", capacity=args.transitions)
        demo = ReplayBuffer(client, "b-demo", capacity=args.transitions)
        for start in range(0, args.transitions, 2000):
            online.add(_rows(rng, min(2000, args.transitions - start)))
        demo.add(_rows(rng, max(1, args.transitions // 10)))
        sampler = MixedSampler(online, demo)
        for _ in range(10):
            sampler.sample(args.batch, rng)
        lat = []
        for _ in range(200):
            t0 = time.perf_counter()
            sampler.sample(args.batch, rng)
            lat.append(time.perf_counter() - t0)
        ckpt = args.checkpoint or _checkpoint(Path(tmp))
        learner = AWACLearner(t1_agent(ckpt, ExplorationSpec("structrl", 0.1)), AWACUpdateConfig())
        batches = [sampler.sample(args.batch, rng) for _ in range(8)]
        rates = {}
        for actor in (False, True):
            for b in batches[:3]:
                learner.update(b, actor=actor)
            t0 = time.perf_counter()
            for i in range(args.updates):
                learner.update(batches[i % len(batches)], actor=actor)
            rates["critic_and_actor" if actor else "critic_only"] = args.updates / (time.perf_counter() - t0)
    result = {
        "transitions": args.transitions, "batch": args.batch, "threads": args.threads,
        "sample_p50_ms": float(np.percentile(lat, 50) * 1e3), "sample_p99_ms": float(np.percentile(lat, 99) * 1e3),
        "critic_updates_per_s": rates["critic_only"], "critic_actor_updates_per_s": rates["critic_and_actor"],
    }  # fmt: skip
    print(json.dumps(result, indent=2))
    print(f"replay sample of {args.batch}: p50 {result['sample_p50_ms']:.1f} ms, p99 {result['sample_p99_ms']:.1f} ms; "
          f"critic updates/s {rates['critic_only']:.1f}, critic+actor {rates['critic_and_actor']:.1f} "
          f"(batch {args.batch}, {args.threads} torch threads)")  # fmt: skip


if __name__ == "__main__":
    main()
