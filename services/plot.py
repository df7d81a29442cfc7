"""`structrl plot`: learning curves of several runs (success against env steps) in one PNG.

Runs are grouped by method; each group shows the mean over its seeds and the min-max spread,
using each run's evals.jsonl (success at end on the fixed evaluation seeds).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def load_run(run_dir: Path) -> tuple[str, np.ndarray, np.ndarray]:
    cfg = json.loads((run_dir / "config.json").read_text())
    rows = [json.loads(line) for line in (run_dir / "evals.jsonl").read_text().splitlines() if line.strip()]
    if not rows:
        raise ValueError(f"{run_dir} has no evaluations yet")
    rows.sort(key=lambda r: r["env_steps"])
    return cfg["method"], np.array([r["env_steps"] for r in rows]), np.array([r["success_at_end"] for r in rows])


def plot_runs(run_dirs: list[Path], out: Path, *, title: str = "") -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for d in run_dirs:
        m, x, y = load_run(d)
        groups[m].append((x, y))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    summary = {}
    for m, curves in sorted(groups.items()):
        grid = np.unique(np.concatenate([x for x, _ in curves]))
        ys = np.stack([np.interp(grid, x, y) for x, y in curves])
        mean = ys.mean(0)
        ax.plot(grid, mean, label=f"{m} (n={len(curves)})")
        if len(curves) > 1:
            ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.2)
        summary[m] = {"seeds": len(curves), "final_mean": float(mean[-1]), "final_min": float(ys[:, -1].min()),
                      "final_max": float(ys[:, -1].max())}  # fmt: skip
    ax.set(xlabel="env steps", ylabel="success at end (eval seeds)", ylim=(-0.02, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return summary
