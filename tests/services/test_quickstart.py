"""`structrl quickstart` end to end at tiny sizes: demos, SFT, evaluation, PPO on local Ray and a
local redis-server, and the fine-tuned policy evaluated on the SFT policy's seeds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def test_quickstart_compares_the_sft_and_fine_tuned_policies_on_the_same_seeds(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    env.pop("REDIS_URL", None), env.pop("RAY_ADDRESS", None)
    args = ["quickstart", "--demos", "1", "--sft-steps", "5", "--eval-episodes", "2", "--videos", "0", "--workers",
            "1", "--train-env-steps", "3000", "--model.width", "32", "--model.depth", "1", "--model.heads", "2",
            "--heldout-seed", "7000", "--seed", "3", "--out", "out"]  # fmt: skip
    r = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=900, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "out"
    report = json.loads((out / "quickstart.json").read_text())
    sft, ppo = report["sft"], report["ppo"]
    assert [e["seed"] for e in sft["episodes"]] == [e["seed"] for e in ppo["episodes"]] == [7000, 7001]
    assert report["train"]["status"] == "finished" and report["train"]["env_steps"] >= 3000
    assert report["train"]["seed"] == 3
    # the demos of seed 3, and the fine-tuned checkpoint (not the SFT one) evaluated after training
    assert (tmp_path / "data" / "demos" / "PushCube-v1" / "pd_ee_delta_pose-n1-seed3" / "manifest.json").exists()
    assert "/train/" in ppo["checkpoint"] and ppo["checkpoint"] == report["train"]["checkpoint"]
    assert "on the same 2 held-out seeds (7000+): SFT" in r.stdout and report["comparison"] in r.stdout
    assert (out / "plots" / "learning_curve.png").stat().st_size > 0
