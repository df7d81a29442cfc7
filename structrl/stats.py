"""Statistics of learning runs: bootstrap intervals, env steps to a success threshold, and a
two-sample test, on plain numpy (no IO).

- `steps_to_threshold(steps, success, thr)`: the first evaluation's env steps at which success
  reached `thr` (None: never within the run).
- `bootstrap_ci(values, stat, level)`: the percentile bootstrap interval of a statistic over
  independent runs (seeds), with a fixed generator so a report is reproducible.
- `steps_to_threshold_ci(runs, thr)`: the mean env steps to `thr` over the seeds that reached it,
  its bootstrap interval, and how many seeds reached it (a seed that never did is censored, and
  counted, not imputed).
- `welch_t(a, b)`: Welch's unequal-variance t statistic, its degrees of freedom and two-sided p.
- `binomial_se(p, n)`: the standard error of a success rate measured on n episodes.
- `mcnemar_exact(a, b)`: two policies' successes on the same episodes (seeds) compared pairwise:
  the episodes only one of them solved, and the exact two-sided binomial p-value on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np


def steps_to_threshold(steps: Sequence[float], success: Sequence[float], threshold: float) -> float | None:
    """Env steps at the first evaluation whose success is >= threshold, in the order of `steps`."""
    order = np.argsort(np.asarray(steps, dtype=float), kind="stable")
    s = np.asarray(steps, dtype=float)[order]
    y = np.asarray(success, dtype=float)[order]
    if s.shape != y.shape:
        raise ValueError(f"steps and success differ in length: {s.shape} vs {y.shape}")
    hit = np.flatnonzero(y >= threshold)
    return float(s[hit[0]]) if hit.size else None


def bootstrap_ci(
    values: Sequence[float],
    stat: Callable[[np.ndarray], float] = np.mean,
    *,
    level: float = 0.95,
    resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """The percentile bootstrap interval of `stat` over `values` (resampled with replacement)."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError("bootstrap_ci needs a non-empty 1-d sample")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(resamples, x.size))
    stats = np.array([stat(x[row]) for row in idx]) if stat is not np.mean else x[idx].mean(axis=1)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def steps_to_threshold_ci(
    runs: Sequence[tuple[Sequence[float], Sequence[float]]], threshold: float, *, level: float = 0.95, seed: int = 0
) -> dict:
    """Over runs given as (env_steps, success) curves: how many reached `threshold`, the mean env
    steps to it over those that did, and that mean's bootstrap interval (None where fewer than one
    reached it; the interval of a single reaching run is that run's value)."""
    hits = [steps_to_threshold(s, y, threshold) for s, y in runs]
    reached = [h for h in hits if h is not None]
    out = {"threshold": threshold, "runs": len(hits), "reached": len(reached), "mean": None, "ci": None}
    if reached:
        out["mean"] = float(np.mean(reached))
        out["ci"] = bootstrap_ci(reached, level=level, seed=seed)
    return out


def welch_t(a: Sequence[float], b: Sequence[float]) -> dict:
    """Welch's t-test of mean(a) == mean(b): t, the Welch-Satterthwaite degrees of freedom, and
    the two-sided p-value from Student's t distribution."""
    from scipy.stats import t as student_t

    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.size < 2 or y.size < 2:
        raise ValueError("welch_t needs at least two values in each sample")
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    if vx + vy == 0:
        same = bool(x.mean() == y.mean())
        return {"t": 0.0 if same else math.copysign(math.inf, x.mean() - y.mean()), "df": math.nan,
                "p": 1.0 if same else 0.0}  # fmt: skip
    t = (x.mean() - y.mean()) / math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    return {"t": float(t), "df": float(df), "p": float(2 * student_t.sf(abs(t), df))}


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """McNemar's exact test of two policies evaluated on the same episodes: `only_a` / `only_b`
    count the episodes one solved and the other did not; under "equally good" each such episode is
    a fair coin, so p = min(1, 2 P[Binomial(n, 1/2) <= min(only_a, only_b)]) with n their sum."""
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"mcnemar_exact needs two equal-length 1-D sequences, got {x.shape} and {y.shape}")
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    n, k = only_a + only_b, min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n if n else 1.0
    return {"only_a": only_a, "only_b": only_b, "p": min(1.0, 2 * tail)}


def binomial_se(p: float, n: int) -> float:
    """Standard error of a success rate p measured on n independent episodes."""
    if n < 1:
        raise ValueError("n must be >= 1")
    return math.sqrt(p * (1 - p) / n)


def chunk_noise_stats(action: np.ndarray, clean: np.ndarray, groups: dict[str, Sequence[int]]) -> dict[str, float]:
    """What the exploration did to executed chunks [N, C, D] against the noise-free decoder output:

    - `noise_lag1_<group>`: the lag-1 autocorrelation along the chunk of the executed noise
      e = action - clean, pooled over rows and the group's dims, sum(e_k e_{k+1}) /
      sqrt(sum e_k^2 sum e_{k+1}^2) (uncentred: the noise has mean zero); NaN without noise;
    - `jerk_executed` / `jerk_clean`: the mean squared second difference along the chunk,
      ||a_{k+1} - 2 a_k + a_{k-1}||^2 over the pos and rot dims. The actions are end-effector delta
      poses (velocity commands), so this is the jerk up to the control period's square.
    """
    a, c = np.asarray(action, dtype=np.float64), np.asarray(clean, dtype=np.float64)
    if a.shape != c.shape or a.ndim != 3:
        raise ValueError(f"action and clean must both be [N, C, D], got {a.shape} and {c.shape}")
    e = a - c
    out: dict[str, float] = {}
    for name, dims in groups.items():
        dims = list(dims)
        if not dims or a.shape[1] < 2:
            continue
        x, y = e[:, :-1, dims], e[:, 1:, dims]
        den = math.sqrt(float((x * x).sum()) * float((y * y).sum()))
        out[f"noise_lag1_{name}"] = float((x * y).sum()) / den if den > 0 else math.nan
    motion = [d for g in ("pos", "rot") for d in groups.get(g, ())]
    if motion and a.shape[1] >= 3:
        for key, arr in (("jerk_executed", a), ("jerk_clean", c)):
            d2 = arr[:, 2:, motion] - 2 * arr[:, 1:-1, motion] + arr[:, :-2, motion]
            out[key] = float((d2**2).sum(axis=-1).mean())
    return out
