"""The learning-run statistics against hand-computed cases and independent references."""

import math

import numpy as np
import pytest

from structrl.stats import (
    binomial_se,
    bootstrap_ci,
    mcnemar_exact,
    steps_to_threshold,
    steps_to_threshold_ci,
    welch_t,
)


def test_steps_to_threshold_is_the_first_evaluation_at_or_above_it():
    steps, success = [0, 10, 20, 30, 40], [0.3, 0.5, 0.45, 0.8, 0.9]
    assert steps_to_threshold(steps, success, 0.5) == 10
    assert steps_to_threshold(steps, success, 0.8) == 30  # reached exactly
    assert steps_to_threshold(steps, success, 0.95) is None
    assert steps_to_threshold(steps, success, 0.3) == 0
    # order of the evaluations is by env steps, not by position
    assert steps_to_threshold([30, 0, 10], [0.9, 0.1, 0.85], 0.8) == 10


def test_steps_to_threshold_over_seeds_counts_censored_runs_and_averages_the_rest():
    runs = [([0, 10, 20], [0.2, 0.8, 0.9]), ([0, 10, 20], [0.2, 0.4, 0.85]), ([0, 10, 20], [0.2, 0.3, 0.4])]
    out = steps_to_threshold_ci(runs, 0.8)
    assert (out["runs"], out["reached"], out["mean"]) == (3, 2, 15.0)
    lo, hi = out["ci"]
    assert 10 <= lo <= 15 <= hi <= 20  # resamples of {10, 20}: means in [10, 20]
    none = steps_to_threshold_ci(runs, 0.95)
    assert none["reached"] == 0 and none["mean"] is None and none["ci"] is None


def test_bootstrap_interval_matches_a_slow_resampling_loop_and_covers_the_mean():
    x = np.array([0.5, 0.6, 0.52, 0.7, 0.58])
    lo, hi = bootstrap_ci(x, resamples=2000, seed=3)
    # the same resamples drawn one at a time
    rng = np.random.default_rng(3)
    idx = rng.integers(0, x.size, size=(2000, x.size))
    means = [sum(x[j] for j in row) / x.size for row in idx]
    assert (lo, hi) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))
    assert lo < x.mean() < hi
    assert x.min() <= lo and hi <= x.max()
    # a generic statistic goes through the per-resample path and agrees with the vectorised mean
    assert bootstrap_ci(x, stat=lambda v: float(np.mean(v)), resamples=2000, seed=3) == pytest.approx((lo, hi))
    assert bootstrap_ci([0.4, 0.4, 0.4]) == pytest.approx((0.4, 0.4))
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_ci([])


def test_welch_t_matches_scipys_unequal_variance_test_and_a_hand_computation():
    from scipy.stats import ttest_ind

    a, b = [0.54, 0.50, 0.56, 0.61, 0.47], [0.60, 0.58, 0.64]
    out = welch_t(a, b)
    ref = ttest_ind(a, b, equal_var=False)
    assert out["t"] == pytest.approx(ref.statistic) and out["p"] == pytest.approx(ref.pvalue)
    va, vb = np.var(a, ddof=1) / 5, np.var(b, ddof=1) / 3
    assert out["t"] == pytest.approx((np.mean(a) - np.mean(b)) / math.sqrt(va + vb))
    assert out["df"] == pytest.approx((va + vb) ** 2 / (va**2 / 4 + vb**2 / 2))
    assert welch_t([0.5, 0.5], [0.5, 0.5])["p"] == 1.0


def test_binomial_standard_error():
    assert binomial_se(0.5, 100) == pytest.approx(0.05)
    assert binomial_se(0.0, 50) == 0.0


def test_chunk_noise_stats_against_a_slow_loop_and_the_ar1_law():
    import torch

    from structrl.envs.groups import action_groups
    from structrl.noise import StructuredLaw
    from structrl.stats import chunk_noise_stats

    groups = action_groups("pd_ee_delta_pose")
    names = {g: list(groups.indices(g)) for g in ("pos", "rot", "grip")}
    n, c, d = 4000, 10, groups.action_dim
    rho = torch.tensor([0.8] * 3 + [0.3] * 3 + [0.0])
    law = StructuredLaw(torch.full((n, c, d), 0.05), rho)
    gen = torch.Generator().manual_seed(0)
    noise = law.draw(gen).numpy()
    clean = np.random.default_rng(1).normal(size=(n, c, d))
    out = chunk_noise_stats(clean + noise, clean, names)
    # the AR(1) law's own correlation per group
    assert out["noise_lag1_pos"] == pytest.approx(0.8, abs=0.01)
    assert out["noise_lag1_rot"] == pytest.approx(0.3, abs=0.02)
    assert out["noise_lag1_grip"] == pytest.approx(0.0, abs=0.02)
    # a slow loop on a small case
    rng = np.random.default_rng(2)
    a, cl = rng.normal(size=(3, 5, 7)), rng.normal(size=(3, 5, 7))
    small = chunk_noise_stats(a, cl, names)
    e = a - cl
    num = sum(e[i, k, j] * e[i, k + 1, j] for i in range(3) for k in range(4) for j in names["pos"])
    s0 = sum(e[i, k, j] ** 2 for i in range(3) for k in range(4) for j in names["pos"])
    s1 = sum(e[i, k + 1, j] ** 2 for i in range(3) for k in range(4) for j in names["pos"])
    assert small["noise_lag1_pos"] == pytest.approx(num / math.sqrt(s0 * s1))
    motion = names["pos"] + names["rot"]
    jerk = sum(sum((a[i, k + 1, j] - 2 * a[i, k, j] + a[i, k - 1, j]) ** 2 for j in motion)
               for i in range(3) for k in range(1, 4)) / 9  # fmt: skip
    assert small["jerk_executed"] == pytest.approx(jerk)
    assert math.isnan(chunk_noise_stats(cl, cl, names)["noise_lag1_pos"])


def test_mcnemar_exact_against_hand_cases_and_scipys_binomial_test():
    from scipy.stats import binomtest

    # 11 episodes solved by b only, none by a only: p = 2 / 2**11
    a = [True] * 20 + [False] * 30
    b = [True] * 31 + [False] * 19
    assert mcnemar_exact(a, b) == {"only_a": 0, "only_b": 11, "p": pytest.approx(2 / 2**11)}
    assert mcnemar_exact(a, a) == {"only_a": 0, "only_b": 0, "p": 1.0}
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = rng.random(50) < 0.5, rng.random(50) < 0.6
        r = mcnemar_exact(x, y)
        n = r["only_a"] + r["only_b"]
        assert r["only_a"] == int((x & ~y).sum()) and r["only_b"] == int((~x & y).sum())
        if n:
            assert r["p"] == pytest.approx(binomtest(r["only_a"], n, 0.5).pvalue)
    with pytest.raises(ValueError, match="equal-length"):
        mcnemar_exact([True], [True, False])
