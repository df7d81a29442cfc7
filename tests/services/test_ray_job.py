"""`ray job submit` against a local `ray start --head` cluster runs `structrl train` to the end."""

from __future__ import annotations

import itertools
import json
import math
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_ray_job_submit_runs_training(tmp_path, pushcube_demos):
    from structrl.sft import ModelSize, SFTConfig, train_sft

    ckpt = train_sft(SFTConfig(demos=str(pushcube_demos), out_dir=str(tmp_path / "sft"), steps=5, batch_size=16,
                               model=ModelSize(width=32, depth=1, heads=2)))  # fmt: skip
    out = tmp_path / "train"
    r = subprocess.run(
        ["bash", str(ROOT / "scripts" / "ray_job_check.sh"), str(ckpt), "--max-iterations", "2", "--segment-chunks",
         "4", "--segments-per-update", "2", "--eval-episodes", "1", "--max-episode-steps", "10", "--out-dir",
         str(out), "--run-id", "job"],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    log = r.stdout + r.stderr
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # the job as the cluster recorded it (Ray's job API, read back by the script before the cluster stops)
    (submitted,) = set(re.findall(r"Job '([\w-]+)' submitted successfully", log))
    (record,) = [json.loads(line.split("recorded job:", 1)[1]) for line in log.splitlines() if "recorded job:" in line]
    assert record["submission_id"] == submitted and record["status"] == "SUCCEEDED", record
    assert record["entrypoint"].split()[1:4] == ["train", "--checkpoint", str(ckpt)], record

    # what the job wrote: two PPO updates of 2 segments x 4 chunks, weights published, evaluated
    run = out / "job"
    history = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines()]
    assert [(h["iteration"], h["version"], h["transitions"]) for h in history] == [(1, 1, 8), (2, 2, 8)]
    assert all(0 < h["batch_env_steps"] <= 8 * 5 for h in history)  # 8 chunks of at most C = 5 steps
    assert [h["env_steps"] for h in history] == list(itertools.accumulate(h["batch_env_steps"] for h in history))
    assert all(math.isfinite(h["loss"]) and h["worker_restarts"] == 0 for h in history)
    evals = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()]
    assert evals[-1]["version"] == 2 and evals[-1]["episodes"] == 1
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["version"] == 2
    assert summary["run_id"] == "job" and summary["env_steps"] == history[-1]["env_steps"]
    assert summary["final_eval_success"] == evals[-1]["success_at_end"] and summary["worker_restarts"] == 0
    final = Path(summary["checkpoint"])
    assert final.name == "step_00000002" and (final / "config.json").exists()
