"""Cost of PPO with a VLA: a rollout worker's env steps per second, the rollout queue's frame files,
and one PPO update on the segments.

1. SFT of --policy for one step on two synthetic demos of --task's rgb-mode state with --cameras at
   --image-size (tests/vla_demos.py's layout): a policy to act with, not a good one.
2. A rollout worker's loop without Redis: `SegmentCollector` on the policy's env
   (`Agent.observe_in`: its cameras rendered at its size) collects --segments segments of
   --chunks chunks after one warm-up segment; prints env steps per second over them, and the
   median milliseconds of one chunk's `Agent.act` alone (the policy's share of a chunk).
3. The frames of one segment as the rollout queue stores them: raw bytes, the bytes of
   --rollout-images' codec (`encode_frames`, one file per array; zstd, the queue's default) and
   the milliseconds to encode and to decode them.
4. `PPOLearner.update` on the collected segments (--epochs, --minibatch; the frozen-VLM default),
   --updates times after one warm-up update; prints the median and each update's seconds.

Usage: OMP_NUM_THREADS=1 python bench/vla_ppo_cost.py [--task PushCube-v1] [--cameras base hand]
       [--image-size 64] [--policy pi0-tiny] [--chunks 8] [--segments 4] [--epochs 1]
       [--minibatch 16] [--updates 3] [--rollout-images zstd|png] [--out /tmp/vla_ppo_cost]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def add_policy_args(p: argparse.ArgumentParser) -> None:
    """The options of the policy a VLA bench builds (`one_step_checkpoint`)."""
    p.add_argument("--task", default="PushCube-v1")
    p.add_argument("--state-dim", type=int, default=25, help="the task's rgb-mode state width (PushCube-v1: 25)")
    p.add_argument("--cameras", nargs="+", default=["base", "hand"])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--policy", default="pi0-tiny")


def one_step_checkpoint(args: argparse.Namespace, out: Path) -> Path:
    """SFT of --policy for one step on two synthetic demos of --task's rgb-mode state with --cameras
    at --image-size (tests/vla_demos.py's layout), in a fresh `out`: the preset's shapes, not a
    good policy."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from vla_demos import synthetic_image_demos

    from structrl.sft import SFTConfig, train_sft

    shutil.rmtree(out, ignore_errors=True)
    demos = synthetic_image_demos(out / "demos", task=args.task, cameras=tuple(args.cameras),
                                  image_size=args.image_size, state_dim=args.state_dim, num=2)  # fmt: skip
    return train_sft(SFTConfig(demos=(str(demos),), out_dir=str(out / "sft"), policy=args.policy,
                               image_size=args.image_size, steps=1, batch_size=4, warmup_steps=1))  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_policy_args(p)
    p.add_argument("--chunks", type=int, default=8)
    p.add_argument("--segments", type=int, default=4)
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--minibatch", type=int, default=16)
    p.add_argument("--updates", type=int, default=3)
    p.add_argument("--rollout-images", choices=("zstd", "png"), default="zstd")
    p.add_argument("--out", default="/tmp/vla_ppo_cost")
    args = p.parse_args()

    import torch

    from services.store.images import ImageCodec, decode_frames, encode_frames
    from structrl.agent import Agent
    from structrl.envs import ChunkedEnv, EnvSpec
    from structrl.learners.ppo import PPOConfig, PPOLearner
    from structrl.rollout import SegmentCollector

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    cameras = tuple(args.cameras)
    ckpt = one_step_checkpoint(args, Path(args.out))

    agent = Agent.from_checkpoint(ckpt).eval()
    spec = agent.observe_in(EnvSpec(task=args.task, backend="cpu"))
    t0 = time.perf_counter()
    env = ChunkedEnv(spec)
    collector = SegmentCollector(agent, env, worker_seed=0)
    env_s = time.perf_counter() - t0
    collector.collect(args.chunks)  # warm-up
    t0 = time.perf_counter()
    segments = [collector.collect(args.chunks) for _ in range(args.segments)]
    rollout_s = time.perf_counter() - t0
    steps = sum(s.env_steps for s in segments)
    acts = []  # the policy's share: one chunk's act on the env's current observation
    for _ in range(10):
        t0 = time.perf_counter()
        agent.act(collector._obs, generator=torch.Generator().manual_seed(0))  # noqa: SLF001
        acts.append(time.perf_counter() - t0)

    codec = ImageCodec(args.rollout_images)
    seg = segments[0]
    frames = {f"images/{c}": x for c, x in seg.images.items()}
    frames.update({f"final_images/{c}": x for c, x in seg.final_images.items() if len(x)})
    t0 = time.perf_counter()
    files = {k: encode_frames(codec, x) for k, x in frames.items()}
    encode_ms = 1000 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for k, data in files.items():
        decode_frames(codec, data, frames[k].shape, k)
    decode_ms = 1000 * (time.perf_counter() - t0)

    learner = PPOLearner(Agent.from_checkpoint(ckpt), PPOConfig(critic_warmup_updates=0, epochs=args.epochs,
                                                                minibatch=args.minibatch))  # fmt: skip
    learner.update(segments)  # warm-up
    updates = []
    for _ in range(args.updates):
        t0 = time.perf_counter()
        learner.update(segments)
        updates.append(time.perf_counter() - t0)

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = {
        "date": time.strftime("%Y-%m-%d"), "commit": commit, "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(), "load_average": os.getloadavg(), "omp_threads": os.environ.get("OMP_NUM_THREADS"),
        "policy": args.policy, "task": args.task, "cameras": list(cameras), "image_size": args.image_size,
        "env_create_s": round(env_s, 1),
        "rollout": {"segments": args.segments, "chunks": args.chunks, "env_steps": steps,
                    "env_steps_per_s": round(steps / rollout_s, 1),
                    "act_ms_median": round(1000 * float(np.median(acts)), 1), "chunk_size": agent.model.chunk_size},
        "segment_frames": {"arrays": len(frames), "raw_bytes": int(sum(x.nbytes for x in frames.values())),
                           "codec": args.rollout_images, "encoded_bytes": int(sum(len(f) for f in files.values())),
                           "encode_ms": round(encode_ms, 1), "decode_ms": round(decode_ms, 1)},
        "update": {"transitions": args.segments * args.chunks, "epochs": args.epochs, "minibatch": args.minibatch,
                   "median_s": round(float(np.median(updates)), 2), "seconds": [round(x, 2) for x in updates]},
    }  # fmt: skip
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
