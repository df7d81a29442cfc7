"""`ray job submit` against a local `ray start --head` cluster runs `structrl train` to the end."""

from __future__ import annotations

import json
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
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "succeeded" in r.stdout + r.stderr
    summary = json.loads((out / "job" / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["version"] == 2
