"""PPO learner updates/s for the default model and batch on this machine's CPU (or a GPU).

Collects one batch as `structrl train` makes it (24 segments of the task preset's 32 chunks:
768 chunk transitions), then times `PPOLearner.update` on it with the default PPO settings
(4 epochs of minibatch 128, i.e. 24 optimiser steps), without the KL early stop so every
update does the same work. Reported with the fused Adam the learner uses and with the
per-tensor loop that torch picks by default on a CPU.

Usage: python bench/learner_update.py --checkpoint runs/sft10/PushCube-v1/checkpoints/latest
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch


def main() -> None:
    from services.process import init_process
    from services.train import TrainConfig, Trainer
    from structrl.agent import Agent
    from structrl.envs import ChunkedEnv
    from structrl.learners.ppo import PPOLearner
    from structrl.rollout import SegmentCollector

    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the learner actor uses 1)")
    args = ap.parse_args()
    init_process(torch_threads=args.threads)
    cfg = TrainConfig(checkpoint=args.checkpoint)
    trainer = Trainer(cfg)
    agent = Agent.from_checkpoint(args.checkpoint, trainer.exploration).eval()
    collector = SegmentCollector(agent, ChunkedEnv(trainer.train_env), worker_seed=0)
    segments = [collector.collect(trainer.segment_chunks) for _ in range(cfg.segments_per_update)]
    ppo = dataclasses.replace(cfg.ppo, critic_warmup_updates=0, target_kl=None)
    out = {"device": args.device, "threads": args.threads, "segments": len(segments),
           "transitions": len(segments) * trainer.segment_chunks}  # fmt: skip
    for name, fused in (("fused_adam", True), ("loop_adam", False)):
        learner = PPOLearner(Agent.from_checkpoint(args.checkpoint, trainer.exploration), ppo, device=args.device)
        if not fused:
            groups = [{k: v for k, v in g.items() if k != "fused"} for g in learner.optimizer.param_groups]
            learner.optimizer = torch.optim.Adam(groups, eps=1e-6, fused=False)
        learner.update(segments)  # warm-up
        times = []
        for _ in range(args.updates):
            t0 = time.perf_counter()
            stats = learner.update(segments)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        median = float(np.median(times))
        out[name] = {"seconds_per_update": round(median, 3), "updates_per_s": round(1 / median, 2),
                     "minibatches": stats["minibatches"]}  # fmt: skip
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
