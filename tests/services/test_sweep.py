"""`structrl sweep`: the spec's checks, the run order, and a real sweep (local Ray, a local
redis-server, ManiSkill) that resumes by skipping what finished."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.sweep import flag_args, load_spec, run_id, run_sweep, train_command


def _write(tmp_path: Path, spec: dict) -> Path:
    p = tmp_path / "spec.yaml"
    p.write_text(yaml.safe_dump(spec, sort_keys=False))
    return p


def test_a_grid_expands_to_labelled_arms_run_seed_by_seed(tmp_path):
    spec = load_spec(_write(tmp_path, {
        "name": "g", "checkpoint": "ck", "seeds": [0, 1],
        "grid": {"sigma": [0.1, 0.2], "method": ["gaussian", "structrl"]},
        "arms": [{"method": "flow_sde", "label": "sde", "seeds": [1, 2], "checkpoint": "other"}],
    }))  # fmt: skip
    assert [a.label for a in spec.arms] == ["gaussian-sigma0.1", "structrl-sigma0.1", "gaussian-sigma0.2",
                                            "structrl-sigma0.2", "sde"]  # fmt: skip
    order = [run_id(a, s) for a, s in spec.runs()]
    assert order[:5] == [f"{a.label}-s0" for a in spec.arms[:4]] + ["gaussian-sigma0.1-s1"]
    assert order[-2:] == ["sde-s1", "sde-s2"] and len(order) == 4 * 2 + 2
    assert spec.arms[-1].checkpoint == "other" and spec.arms[0].checkpoint == "ck"
    assert spec.data_dir == Path("docs/data/g") and spec.out_dir == Path("runs/sweeps/g")


def test_train_flags_are_spelled_as_tyro_reads_them():
    flags = {"ppo.actor_lr": 2e-5, "sigma": None, "tensorboard": False, "ppo.use_regularizer": False, "eval_every": 3}
    expected = ["--ppo.actor-lr", "2e-05", "--sigma", "None", "--no-tensorboard", "--ppo.no-use-regularizer",
                "--eval-every", "3"]  # fmt: skip
    assert flag_args(flags) == expected


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({"checkpoint": "c", "grid": {"method": ["gaussian"]}, "budget": 1}, "unknown key"),
        ({"checkpoint": "c", "grid": {"sigma": [0.1]}}, "grid needs a method"),
        ({"checkpoint": "c", "grid": {"method": []}}, "non-empty list"),
        ({"grid": {"method": ["gaussian"]}}, "no checkpoint"),
        ({"checkpoint": "c"}, "no runs"),
        ({"checkpoint": "c", "arms": [{"method": "gaussian"}, {"method": "gaussian"}]}, "share the label"),
        ({"checkpoint": "c", "arms": [{"sigma": 0.1}]}, r"arms\[0\] needs a method"),
        ({"checkpoint": "c", "train": {"seed": 3}, "grid": {"method": ["gaussian"]}}, "train must map"),
        ({"checkpoint": "c", "heldout": {"episodes": 5, "n": 1}, "grid": {"method": ["gaussian"]}}, "heldout"),
        ({"checkpoint": "c", "grid": {"method": ["gaussian"]}, "compare": [["gaussian"]]}, r"\[label, label\] pairs"),
        ({"checkpoint": "c", "grid": {"method": ["gaussian"]}, "compare": [["gaussian", "sde"]]},
         r"compare names \['sde'\], which no arm is"),
    ],
)
def test_a_malformed_spec_is_refused_naming_what_is_wrong(tmp_path, spec, match):
    with pytest.raises(ValueError, match=match):
        load_spec(_write(tmp_path, spec))


def test_a_dry_run_prints_every_command_and_writes_nothing(tmp_path, capsys):
    spec = load_spec(_write(tmp_path, {"name": "d", "checkpoint": "ck", "seeds": [0, 1],
                                       "out_dir": str(tmp_path / "runs"), "data_dir": str(tmp_path / "data"),
                                       "grid": {"method": ["gaussian", "structrl"]}}))  # fmt: skip
    result = run_sweep(spec, dry_run=True)
    printed = capsys.readouterr().out
    assert result["ran"] == [] and result["skipped"] == []
    assert printed.count("== sweep d: run ") == 4 and printed.count(" train ") == 4
    assert "--run-id structrl-s1" in printed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.yaml"]


def test_a_run_dir_that_another_command_made_is_refused_not_reused(tmp_path):
    """A finished run left under the same run id by another spec (another checkpoint, say) is
    neither evaluated nor copied as this spec's; the sweep names it and stops."""
    raw = {"name": "r", "checkpoint": "new-ckpt", "out_dir": str(tmp_path / "runs"), "data_dir": str(tmp_path / "data"),
           "grid": {"method": ["gaussian"]}}  # fmt: skip
    spec = load_spec(_write(tmp_path, raw))
    old = tmp_path / "runs" / "gaussian-s0"
    old.mkdir(parents=True)
    (old / "summary.json").write_text(json.dumps({"status": "finished", "checkpoint": "old-ckpt"}))
    with pytest.raises(ValueError, match=r"gaussian-s0 holds a run that another command made \(unknown\)"):
        run_sweep(spec)
    (old / "sweep_command.json").write_text(json.dumps(["-m", "services.cli", "train", "--checkpoint", "old-ckpt"]))
    with pytest.raises(ValueError, match=r"another command made \(-m services.cli train --checkpoint old-ckpt\)"):
        run_sweep(spec)
    assert not (tmp_path / "data" / "gaussian-s0").exists()


def _sweep(spec_path: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    env.pop("REDIS_URL", None), env.pop("RAY_ADDRESS", None)
    return subprocess.run([sys.executable, "-m", "services.cli", "sweep", "--spec", str(spec_path)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600, check=False)  # fmt: skip


def test_a_sweep_runs_trains_and_evaluates_then_skips_what_finished(tmp_path, sft_checkpoint):
    spec = {"name": "tiny", "checkpoint": sft_checkpoint, "out_dir": str(tmp_path / "runs"),
            "data_dir": str(tmp_path / "data"), "heldout": {"episodes": 2, "seed": 500},
            "train": {"workers": 1, "segment_chunks": 4, "segments_per_update": 2, "total_env_steps": 10**9,
                      "max_iterations": 2, "eval_every": 2, "eval_episodes": 1, "checkpoint_every": 2,
                      "max_episode_steps": 20, "tensorboard": False, "ppo.epochs": 1, "ppo.minibatch": 8,
                      "ppo.critic_warmup_updates": 1},
            "grid": {"method": ["gaussian"], "sigma": [0.1]}}  # fmt: skip
    path = _write(tmp_path, spec)
    out = _sweep(path, tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "1 run(s) done now, 0 finished before" in out.stdout
    data = tmp_path / "data" / "gaussian-sigma0.1-s0"
    assert sorted(p.name for p in data.iterdir()) == ["config.json", "evals.jsonl", "heldout.json",
                                                      "history.jsonl", "summary.json"]  # fmt: skip
    cfg = json.loads((data / "config.json").read_text())
    assert (cfg["method"], cfg["sigma"], cfg["workers"], cfg["seed"]) == ("gaussian", 0.1, 1, 0)
    held = json.loads((data / "heldout.json").read_text())
    assert len(held["episodes"]) == 2
    assert json.loads((data / "summary.json").read_text())["status"] == "finished"
    report = json.loads((tmp_path / "data" / "report.json").read_text())
    assert report["arms"][0]["seeds"] == 1 and report["arms"][0]["heldout"]["values"] == [held["success_at_end"]]
    assert (tmp_path / "data" / "sweep.yaml").read_text() == path.read_text()

    # finished: nothing starts again
    history = (data / "history.jsonl").read_text()
    again = _sweep(path, tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "0 run(s) done now, 1 finished before" in again.stdout and "== sweep" not in again.stdout

    # trained but not evaluated: only the held-out evaluation runs, the training is not repeated
    (data / "heldout.json").unlink()
    third = _sweep(path, tmp_path)
    assert third.returncode == 0, third.stderr[-3000:]
    assert "1 run(s) done now" in third.stdout and "it    1" not in third.stdout
    assert (data / "heldout.json").exists() and (data / "history.jsonl").read_text() == history


def test_a_run_is_paired_with_its_start_on_the_same_seeds():
    from services.sweep import paired_against

    def report(wins: list[bool], seed: int = 300_000) -> dict:
        return {"success_at_end": sum(wins) / len(wins),
                "episodes": [{"seed": seed + i, "success_at_end": w} for i, w in enumerate(wins)]}  # fmt: skip

    start = report([True, True, False, False, False, False])
    run = report([True, False, True, True, True, False])
    # seed 1 solved by the start only; seeds 2-4 by the run only: p = 2 * P[Bin(4, 1/2) <= 1] = 10 / 16
    assert paired_against(start, run) == {"start": 2 / 6, "only_start": 1, "only_run": 3, "p": 10 / 16}
    assert paired_against(start, report([True] * 6, seed=0)) is None  # other seeds: nothing to pair


def test_two_arms_are_compared_over_seeds_and_over_paired_episodes(tmp_path):
    """Welch's t over the seeds' held-out success, McNemar's exact test over the episodes paired by
    run seed and env seed; a seed only one arm finished is left out."""
    from services.sweep import report
    from structrl.stats import mcnemar_exact, welch_t

    spec = load_spec(_write(tmp_path, {
        "name": "cmp", "checkpoint": "ck", "data_dir": str(tmp_path / "data"), "heldout": {"episodes": 4, "seed": 9},
        "arms": [{"method": "structrl", "label": "s", "seeds": [0, 1, 2]},
                 {"method": "gaussian", "label": "g", "seeds": [0, 1]}],
        "compare": [["s", "g"]],
    }))  # fmt: skip
    wins = {("s", 0): [1, 1, 1, 0], ("s", 1): [1, 1, 0, 0], ("s", 2): [1, 1, 1, 1],
            ("g", 0): [0, 1, 0, 0], ("g", 1): [1, 0, 0, 0]}  # fmt: skip
    for (label, seed), w in wins.items():
        d = spec.data_dir / f"{label}-s{seed}"
        d.mkdir(parents=True)
        episodes = [{"seed": 9 + i, "success_at_end": bool(x)} for i, x in enumerate(w)]
        (d / "heldout.json").write_text(json.dumps({"success_at_end": sum(w) / 4, "episodes": episodes}))
    [c] = report(spec)["comparisons"]
    assert (c["a"], c["b"], c["seeds"]) == ("s", "g", [0, 1])  # s-s2 has no partner
    assert c["a_values"] == [0.75, 0.5] and c["b_values"] == [0.25, 0.25] and c["difference"] == 0.375
    assert c["welch"] == welch_t([0.75, 0.5], [0.25, 0.25])
    # seed 0: s alone on episodes 0 and 2; seed 1: s alone on episode 1; g alone on none
    a = [1, 1, 1, 0, 1, 1, 0, 0]
    b = [0, 1, 0, 0, 1, 0, 0, 0]
    assert c["episodes"] == {"pairs": 8, **mcnemar_exact(a, b)} and c["episodes"]["only_a"] == 3
    assert c["episodes"]["p"] == 0.25  # 2 * P[Bin(3, 1/2) <= 0]
    assert json.loads((spec.data_dir / "report.json").read_text())["comparisons"] == [c]
    for label in ("s", "g"):  # neither arm varies over seeds: Welch's df is undefined, written as null
        for seed in (0, 1):
            path = spec.data_dir / f"{label}-s{seed}" / "heldout.json"
            path.write_text(json.dumps({**json.loads(path.read_text()), "success_at_end": 0.5}))
    text = (spec.data_dir / "report.json").read_text() if report(spec) else ""
    assert "NaN" not in text and json.loads(text)["comparisons"][0]["welch"]["df"] is None


EXPERIMENTS = sorted((Path(__file__).parents[2] / "experiments").glob("*.yaml"))


@pytest.mark.parametrize("spec", EXPERIMENTS, ids=lambda p: p.name)
def test_every_committed_experiment_spec_parses_into_train_commands_the_cli_accepts(spec):
    # the experiment's command (`structrl sweep --spec ...`) must not fail on its spec or on a flag
    # that `structrl train` no longer has (parsed by the train CLI, stopped before any run starts)
    import tyro

    from services.cli import Flags
    from services.train import TrainConfig

    s = load_spec(spec)
    for arm, seed in s.runs():
        argv = train_command(s, arm, seed)
        assert argv[3] == "train"
        cfg = tyro.cli(Flags[TrainConfig], args=argv[4:])
        assert cfg.seed == seed and cfg.method == arm.method
