"""Cost of pi0 / pi0.5 (random weights) per operation of an RL step, and peak memory.

Times, for a batch of B observations (each with `--cameras` images and a prompt):
  encode            the prefix once (SigLIP per camera + the PaliGemma Gemma; the KV cache)
  velocity          one action-expert call over the cached prefix
  sample            encode + the full T-step Euler chain + StructRL's output noise (a rollout)
  last_step_logp    encode + StructRL's last-step replay log-prob + backward through the expert
  flow_sde_logp     encode + Flow-SDE's one-transition replay log-prob + backward
  full_chain_logp   encode + a replay of all T steps with gradients + backward (the comparison)
and prints milliseconds (median of --repeats, calls interleaved) and the peak memory (CUDA:
torch.cuda.max_memory_allocated; CPU: the process's peak resident set).

Sizes: --size full is openpi's (SigLIP So400m/14 at 224 px, Gemma 2B, Gemma 300M expert, chunk 50,
vocab 257152: about 3.3 B parameters, 13 GB in float32, 6.6 GB with --weights bf16);
--size tiny is the `pi0-tiny` / `pi05-tiny` preset (64 px, chunk 5), for checking the script.
The VLM is frozen (the default RL setting), so backward stops at the cached prefix.

Usage: python bench/vla_cost.py [--family pi0|pi05] [--size tiny|full] [--cameras 3] [--batch 1]
       [--steps 10] [--chunk 50] [--weights float32|bf16] [--autocast] [--device cpu|cuda]
       [--repeats 3] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import time
from pathlib import Path

import torch

from structrl.envs.groups import action_groups
from structrl.exploration import make_scheme
from structrl.models import Observation, build_model
from structrl.models.vla import WordTokenizer, vla_preset, word_vocabulary
from structrl.models.vla.config import PALIGEMMA_VOCAB
from structrl.models.vla.pi0 import count_parameters

PROMPT = "pick up the red cube and lift it"
CAMERA_NAMES = ("base", "left_wrist", "right_wrist")


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_interleaved(fns: dict, repeats: int, device: torch.device) -> dict[str, float]:
    """Median ms per call of each function (one warm-up call each), calls interleaved."""
    for fn in fns.values():
        fn()
    sync(device)
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            sync(device)
            samples[k].append(time.perf_counter() - t0)
    return {k: round(1e3 * statistics.median(v), 3) for k, v in samples.items()}


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--family", choices=("pi0", "pi05"), default="pi0")
    ap.add_argument("--size", choices=("tiny", "full"), default="tiny")
    ap.add_argument("--cameras", type=int, default=3, choices=(1, 2, 3))
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=None, help="chunk size (default: the preset's, 50 at full size)")
    ap.add_argument("--weights", choices=("float32", "bf16"), default="float32")
    ap.add_argument("--autocast", action="store_true", help="bf16 autocast over float32 weights")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    pi05 = args.family == "pi05"
    state_dim, action_dim = 9, 7
    tokenizer = WordTokenizer(word_vocabulary([PROMPT], pi05=pi05)).spec()
    overrides = dict(action_dim=action_dim, state_dim=state_dim, cameras=CAMERA_NAMES[: args.cameras],
                     tokenizer=tokenizer, groups=action_groups("pd_ee_delta_pose").to_dict(),
                     autocast_bf16=args.autocast)  # fmt: skip
    if args.chunk is not None:
        overrides["chunk_size"] = args.chunk
    if args.size == "full":
        overrides["vocab_size"] = PALIGEMMA_VOCAB
    config = vla_preset(args.family if args.size == "full" else f"{args.family}-tiny", **overrides)
    t0 = time.perf_counter()
    torch.manual_seed(0)
    with torch.device(device):
        model = build_model(args.family, config)
    if args.weights == "bf16":
        model = model.to(torch.bfloat16)
    model.eval()
    build_s = time.perf_counter() - t0

    b, size, c, d = args.batch, config.vision.image_size, config.chunk_size, action_dim
    g = torch.Generator().manual_seed(1)
    images = {cam: torch.randint(0, 256, (b, size, size, 3), generator=g, dtype=torch.uint8).to(device)
              for cam in config.cameras}  # fmt: skip
    obs = Observation(state=(torch.rand(b, state_dim, generator=g) * 2 - 1).to(device), images=images, prompt=PROMPT)
    structrl = make_scheme("structrl", model, denoise_steps=args.steps, sigma=0.1).to(device)
    flow_sde = make_scheme("flow_sde", model, denoise_steps=args.steps).to(device)
    full_chain = make_scheme("structrl", model, denoise_steps=args.steps, sigma=0.1, replay_depth=args.steps).to(device)
    with torch.no_grad():
        ctx = model.encode(obs)
        sampled = structrl.sample(model, ctx, torch.Generator(device).manual_seed(2))
        sampled_sde = flow_sde.sample(model, ctx, torch.Generator(device).manual_seed(3))
        sampled_full = full_chain.sample(model, ctx, torch.Generator(device).manual_seed(2))
    x_t, t = torch.randn(b, c, d, device=device), torch.tensor(0.5, device=device)

    def encode():
        with torch.no_grad():
            model.encode(obs)

    def velocity():
        with torch.no_grad():
            model.velocity(x_t, t, ctx)

    def sample():
        with torch.no_grad():
            structrl.sample(model, model.encode(obs), torch.Generator(device).manual_seed(2))

    def replay(scheme, record):
        def run():
            model.zero_grad(set_to_none=True)
            scheme.log_prob(model, model.encode(obs), record).sum().backward()

        return run

    ms = timed_interleaved(
        {
            "encode": encode,
            "velocity": velocity,
            "sample": sample,
            "last_step_logp": replay(structrl, sampled),
            "flow_sde_logp": replay(flow_sde, sampled_sde),
            "full_chain_logp": replay(full_chain, sampled_full),
        },
        args.repeats,
        device,
    )
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "commit": commit(),
        "machine": platform.node(),
        "device": str(device) if device.type != "cuda" else torch.cuda.get_device_name(device),
        "command": "python bench/vla_cost.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v not in (None, False)),
        "family": args.family,
        "size": args.size,
        "cameras": args.cameras,
        "batch": b,
        "chunk": c,
        "steps": args.steps,
        "prefix_tokens": int(ctx.pad.shape[1]),
        "weights": args.weights,
        "autocast_bf16": args.autocast,
        "parameters": count_parameters(model),
        "build_s": round(build_s, 2),
        "ms": ms,
        "ratio_last_step_to_encode_plus_velocity": round(ms["last_step_logp"] / (ms["encode"] + ms["velocity"]), 3),
        "ratio_full_chain_to_last_step": round(ms["full_chain_logp"] / ms["last_step_logp"], 3),
        "peak_memory_mb": round(peak_memory_mb(device), 1),
    }
    print(json.dumps(result, indent=2))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
