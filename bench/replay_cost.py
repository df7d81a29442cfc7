"""Cost of the StructRL log-prob with last-step replay against one decoder forward.

For a batch of B chunks (default 256, C = 5, D = 7, the default decoder) on CPU, times
  forward:   one velocity call v(x_t, t, ctx) with autograd recording (what a replay step runs)
  log_prob:  scheme.log_prob(model, ctx, sampled) with replay depth n (default 1)
  log_prob+backward: the same followed by backward (what a PPO minibatch costs)
and prints milliseconds per call and the ratio log_prob / forward.

Usage: python bench/replay_cost.py [--batch 256] [--depth 1] [--threads 2] [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from structrl.envs.groups import action_groups
from structrl.exploration import ActionSpaceConfig, ActionSpaceScheme
from structrl.models import FlowModelConfig, Observation, TransformerFlow


def timed_interleaved(fns: dict, repeats: int) -> dict[str, float]:
    """Median ms per call of each function, calls interleaved so that all see the same load."""
    for fn in fns.values():
        for _ in range(3):
            fn()
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            samples[k].append(time.perf_counter() - t0)
    return {k: 1e3 * statistics.median(v) for k, v in samples.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--depth", type=int, default=1)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    groups = action_groups("pd_ee_delta_pose")
    model = TransformerFlow(FlowModelConfig(state_dim=42, action_dim=7, chunk_size=5, groups=groups.to_dict()))
    scheme = ActionSpaceScheme(model, ActionSpaceConfig(denoise_steps=args.steps, replay_depth=args.depth))
    obs = Observation(state=torch.randn(args.batch, 42))
    with torch.no_grad():
        sampled = scheme.sample(model, model.encode(obs), torch.Generator().manual_seed(0))
    ctx = model.encode(obs).detach()
    x, t = sampled.latent, torch.full((args.batch,), 0.25)

    def step():
        model.zero_grad(set_to_none=True)
        scheme.log_prob(model, ctx, sampled).mean().backward()

    ms = timed_interleaved(
        {
            "forward": lambda: model.velocity(x, t, ctx),
            "log_prob": lambda: scheme.log_prob(model, ctx, sampled),
            "backward": step,
        },
        args.repeats,
    )
    forward, log_prob, backward = ms["forward"], ms["log_prob"], ms["backward"]
    print(json.dumps({
        "batch": args.batch, "chunk": 5, "action_dim": 7, "replay_depth": args.depth, "threads": args.threads,
        "decoder_forward_ms": round(forward, 3), "log_prob_ms": round(log_prob, 3),
        "log_prob_backward_ms": round(backward, 3), "log_prob_over_forward": round(log_prob / forward, 3),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
