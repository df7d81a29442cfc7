"""`structrl plot`: curves grouped by arm over seeds, and a sweep report's heat map."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.plot import arm_of, plot_heatmap, plot_runs


def _run(root: Path, name: str, points: list[tuple[int, int, float]]) -> Path:
    d = root / name
    d.mkdir(parents=True)
    rows = [{"version": v, "env_steps": s, "success_at_end": y} for v, s, y in points]
    (d / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


def test_curves_group_the_seeds_of_an_arm_and_end_with_the_shortest_run(tmp_path):
    runs = [_run(tmp_path, "structrl-sigma0.1-s0", [(0, 0, 0.3), (1, 100, 0.5), (2, 200, 0.7), (2, 200, 0.7)]),
            _run(tmp_path, "structrl-sigma0.1-s1", [(0, 0, 0.3), (1, 100, 0.3), (2, 200, 0.5), (3, 300, 0.9)]),
            _run(tmp_path, "gaussian-s0", [(0, 0, 0.2), (5, 50, 0.4)])]  # fmt: skip
    out = tmp_path / "curves.png"
    summary = plot_runs(runs, out)
    assert set(summary) == {"structrl-sigma0.1", "gaussian"}
    s = summary["structrl-sigma0.1"]
    assert s["seeds"] == 2 and s["final_mean"] == pytest.approx(0.6)  # at 200 steps: (0.7 + 0.5) / 2
    assert (s["final_min"], s["final_max"]) == (0.5, 0.7)
    assert summary["gaussian"]["final_mean"] == pytest.approx(0.4)
    assert out.stat().st_size > 5000
    assert arm_of(Path("few")) == "few" and arm_of(Path("a-b-s12")) == "a-b"


def test_a_heat_map_places_each_arms_held_out_success(tmp_path):
    def arm(method, lr, sigma, mean):
        return {"method": method, "seeds": 1, "flags": {"ppo.actor_lr": lr, "sigma": sigma},
                "heldout": {"mean": mean}}  # fmt: skip

    arms = [arm("gaussian", 5e-6, 0.05, 0.6), arm("gaussian", 2e-5, 0.1, 0.4), arm("structrl", 5e-6, 0.05, 0.5),
            {"method": "x", "flags": {}, "seeds": 1}]  # fmt: skip
    report = {"name": "g", "arms": arms}
    cells = plot_heatmap(report, tmp_path / "h.png", x="sigma", y="ppo.actor_lr")
    assert cells == {"gaussian ppo.actor_lr=5e-06 sigma=0.05": 0.6, "gaussian ppo.actor_lr=2e-05 sigma=0.1": 0.4,
                     "structrl ppo.actor_lr=5e-06 sigma=0.05": 0.5}  # fmt: skip
    assert (tmp_path / "h.png").stat().st_size > 5000
    with pytest.raises(ValueError, match="has a held-out evaluation"):
        plot_heatmap(report, tmp_path / "h2.png", x="sigma", y="ppo.epochs")


def test_curves_of_an_update_statistic_come_from_the_runs_history(tmp_path):
    """`--metric` not in evals.jsonl: the per-update series of history.jsonl against env steps."""
    runs = []
    for seed, scale in ((0, 0.05), (1, 0.07)):
        d = _run(tmp_path, f"structrl-s{seed}", [(0, 0, 0.3)])
        rows = [{"env_steps": 100 * i, "sigma_pos": scale + 0.01 * i, "approx_kl": None} for i in (2, 1, 3)]
        (d / "history.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        runs.append(d)
    summary = plot_runs(runs, tmp_path / "sigma.png", metric="sigma_pos")
    # at 300 env steps: (0.05 + 0.03 + 0.07 + 0.03) / 2
    assert summary["structrl"]["final_mean"] == pytest.approx(0.09)
    assert (summary["structrl"]["final_min"], summary["structrl"]["final_max"]) == pytest.approx((0.08, 0.10))
    with pytest.raises(ValueError, match="approx_kl"):
        plot_runs(runs, tmp_path / "kl.png", metric="approx_kl")
