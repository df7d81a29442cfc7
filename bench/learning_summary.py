"""Summarise learning runs: per run and per method, initial / final / best evaluation success
and the env steps at which success first reached a threshold.

Usage: python bench/learning_summary.py runs/bench_learning/* [--threshold 0.8]
(`structrl plot --runs ...` draws the curves of the same runs.)
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--threshold", type=float, default=0.8)
    args = ap.parse_args()
    by_method = defaultdict(list)
    rows = []
    for d in map(Path, args.runs):
        if not (d / "evals.jsonl").exists():
            continue
        cfg = json.loads((d / "config.json").read_text())
        evals = sorted((json.loads(x) for x in (d / "evals.jsonl").read_text().splitlines() if x.strip()),
                       key=lambda r: r["env_steps"])  # fmt: skip
        if not evals:
            continue
        ys = [e["success_at_end"] for e in evals]
        hit = next((e["env_steps"] for e in evals if e["success_at_end"] >= args.threshold), None)
        row = {"run": d.name, "method": cfg["method"], "seed": cfg["seed"], "evals": len(evals),
               "env_steps": evals[-1]["env_steps"], "initial": ys[0], "final": ys[-1], "best": max(ys),
               f"steps_to_{args.threshold:g}": hit}  # fmt: skip
        rows.append(row)
        by_method[cfg["method"]].append(row)
    for r in rows:
        print(json.dumps(r))
    for m, rs in sorted(by_method.items()):
        fin = np.array([r["final"] for r in rs])
        print(
            f"{m:20s} seeds {len(rs)}  initial {np.mean([r['initial'] for r in rs]):.2f}  final {fin.mean():.2f} "
            f"+- {fin.std():.2f}  best {np.mean([r['best'] for r in rs]):.2f}  "
            f"reached {args.threshold:g}: {sum(r[f'steps_to_{args.threshold:g}'] is not None for r in rs)}/{len(rs)}"
        )


if __name__ == "__main__":
    main()
