"""Cost of the VLA SFT path: recording RGB demos, then one SFT step of a VLA preset on them.

1. Records --n motion-planned demos of --task with --cameras at --image-size (`generate_demos`,
   one worker) and prints when each finished: the first includes creating the three envs (the
   planner's, the replay source and the rendering target), the later ones are the per-demo cost.
2. Trains --policy on them for --steps steps at --batch (`train_sft`, the frozen-VLM default) and
   prints the median, mean and 90th percentile of the step time after 5 warm-up steps.

Usage: OMP_NUM_THREADS=1 python bench/vla_sft_cost.py [--task PushCube-v1] [--n 3]
       [--cameras base hand] [--image-size 64] [--policy pi0-tiny] [--batch 32] [--steps 45]
       [--out /tmp/vla_sft_cost]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="PushCube-v1")
    p.add_argument("--n", type=int, default=3)
    p.add_argument("--cameras", nargs="+", default=["base", "hand"])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--policy", default="pi0-tiny")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=45)
    p.add_argument("--out", default="/tmp/vla_sft_cost")
    args = p.parse_args()

    from structrl.data.demos import DemoConfig, generate_demos
    from structrl.sft import SFTConfig, train_sft

    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = DemoConfig(task=args.task, num_demos=args.n, seed=0, cameras=tuple(args.cameras), image_size=args.image_size)
    t0 = time.perf_counter()
    done: list[float] = []

    def on_progress(ok: int, _attempts: int) -> None:
        if ok > len(done):  # a demo was kept
            done.append(time.perf_counter() - t0)

    generate_demos(cfg, out / "demos", on_progress=on_progress)
    per_demo = np.diff(done) if len(done) > 1 else np.array([])

    stamps: list[float] = []
    sft = SFTConfig(demos=(str(out / "demos"),), out_dir=str(out / "sft"), policy=args.policy,
                    image_size=args.image_size, steps=args.steps, batch_size=args.batch, checkpoint_every=args.steps,
                    resume=False)  # fmt: skip
    train_sft(sft, on_step=lambda _: stamps.append(time.perf_counter()))
    steps = np.diff(stamps)[5:]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = {
        "date": time.strftime("%Y-%m-%d"), "commit": commit, "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(), "load_average": os.getloadavg(), "omp_threads": os.environ.get("OMP_NUM_THREADS"),
        "demos": {"task": args.task, "n": args.n, "cameras": args.cameras, "image_size": args.image_size,
                  "first_done_s": round(done[0], 1), "per_demo_after_first_s": [round(x, 1) for x in per_demo]},
        "sft_step_ms": {"policy": args.policy, "batch": args.batch, "timed_steps": len(steps),
                        "median": round(1000 * float(np.median(steps)), 1),
                        "mean": round(1000 * float(steps.mean()), 1),
                        "p90": round(1000 * float(np.percentile(steps, 90)), 1)},
    }  # fmt: skip
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
