"""`structrl plot`: learning curves of several runs (success against env steps) in one PNG, and
a sweep's heat map (held-out success over two settings, one panel per method).

Runs are grouped by arm: the run directory's name without its `-s<seed>` suffix (a sweep's run
ids are `<label>-s<seed>`), so the seeds of one setting form one curve. Each curve is the mean
over its seeds of success at end on the run's fixed evaluation seeds (evals.jsonl), with the
min-max spread over seeds shaded and the number of seeds in the legend. Another series can be
drawn the same way: any key of evals.jsonl, or of history.jsonl (one row per PPO update, e.g.
`sigma_pos`, `noise_lag1_pos`, `jerk_executed`, `approx_kl`), against env steps.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np


def arm_of(run_dir: Path) -> str:
    """A run's arm: its directory name without a trailing `-s<seed>`."""
    return re.sub(r"-s\d+$", "", run_dir.name.rstrip("/")) or run_dir.name


SUCCESS = "success_at_end"


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def load_run(run_dir: Path, metric: str = SUCCESS) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, `metric`) of a run by env steps: from its evaluations (one per weight version)
    when they carry `metric`, otherwise from its update history (one per PPO update)."""
    evals = _rows(run_dir / "evals.jsonl")
    if metric in (evals[0] if evals else {SUCCESS: None}):
        if not evals:
            raise ValueError(f"{run_dir} has no evaluations yet")
        rows = sorted({r["version"]: r for r in evals}.values(), key=lambda r: r["env_steps"])
    else:
        rows = [r for r in _rows(run_dir / "history.jsonl") if r.get(metric) is not None]
        if not rows:
            raise ValueError(f"{run_dir}: no {metric!r} in evals.jsonl or history.jsonl")
        rows.sort(key=lambda r: r["env_steps"])
    return np.array([r["env_steps"] for r in rows]), np.array([float(r[metric]) for r in rows])


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_runs(run_dirs: list[Path], out: Path, *, title: str = "", metric: str = SUCCESS) -> dict:
    plt = _pyplot()
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for d in run_dirs:
        groups[arm_of(Path(d))].append(load_run(Path(d), metric))
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    summary = {}
    for arm, curves in sorted(groups.items()):
        # seeds evaluated at different env steps: each curve is interpolated onto the union of them,
        # and the group ends where its shortest run ends (no extrapolation)
        end = min(x[-1] for x, _ in curves)
        grid = np.unique(np.concatenate([x for x, _ in curves]))
        grid = grid[grid <= end]
        ys = np.stack([np.interp(grid, x, y) for x, y in curves])
        mean = ys.mean(0)
        (line,) = ax.plot(grid, mean, label=f"{arm} (n={len(curves)} seed{'s' if len(curves) > 1 else ''})")
        if len(curves) > 1:
            ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.18, color=line.get_color(), linewidth=0)
        summary[arm] = {"seeds": len(curves), "final_mean": float(mean[-1]), "final_min": float(ys[:, -1].min()),
                        "final_max": float(ys[:, -1].max())}  # fmt: skip
    if metric == SUCCESS:
        ax.set(ylabel="success at end (training-time eval seeds)", ylim=(-0.02, 1.02))
    else:
        ax.set(ylabel=metric)
    ax.set(xlabel="env steps", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="mean over seeds; band: min-max", title_fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return summary


def plot_heatmap(report: dict, out: Path, *, x: str, y: str, title: str = "") -> dict:
    """Held-out success (mean over seeds) of a sweep's arms (`structrl sweep`'s report.json) over
    settings `x` and `y` (train flags, e.g. sigma and ppo.actor_lr), one panel per method."""
    plt = _pyplot()
    arms = [a for a in report["arms"] if "heldout" in a and x in a["flags"] and y in a["flags"]]
    if not arms:
        raise ValueError(f"no arm of {report.get('name')!r} has a held-out evaluation and both {x!r} and {y!r}")
    methods = sorted({a["method"] for a in arms})
    xs = sorted({a["flags"][x] for a in arms})
    ys = sorted({a["flags"][y] for a in arms})
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods) + 1.4, 3.8), squeeze=False,
                             layout="constrained")  # fmt: skip
    cells = {}
    for ax, m in zip(axes[0], methods, strict=True):
        grid = np.full((len(ys), len(xs)), np.nan)
        for a in (a for a in arms if a["method"] == m):
            i, j = ys.index(a["flags"][y]), xs.index(a["flags"][x])
            grid[i, j] = a["heldout"]["mean"]
            cells[f"{m} {y}={a['flags'][y]:g} {x}={a['flags'][x]:g}"] = a["heldout"]["mean"]
        im = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", origin="lower", aspect="auto")
        for i, j in np.ndindex(grid.shape):
            if not np.isnan(grid[i, j]):
                ax.text(j, i, f"{100 * grid[i, j]:.0f}", ha="center", va="center",
                        color="black" if grid[i, j] > 0.5 else "white", fontsize=9)  # fmt: skip
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        n = {a["seeds"] for a in arms if a["method"] == m}
        seeds = ", ".join(map(str, sorted(n)))
        ax.set(xlabel=x, ylabel=y if ax is axes[0][0] else "", title=f"{m} (seeds per cell: {seeds})")
    fig.colorbar(im, ax=axes[0].tolist(), label="held-out success at end")
    if title:
        fig.suptitle(title)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return cells
