"""The dilution study: estimators against known processes, and the study on a real checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from structrl.dilution import DilutionConfig, fluctuation_stats, format_tables, lag1_autocorrelation, run_dilution
from structrl.envs.groups import action_groups
from structrl.models import FlowModelConfig, Observation, TransformerFlow
from structrl.noise import ar1_sample


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9])
def test_fluctuation_estimator_recovers_ar1(rho):
    k, m, c = 4, 2000, 6
    sigma = torch.full((k * m, c, 2), 0.3, dtype=torch.float64)
    eps = ar1_sample(sigma, torch.full((2,), rho, dtype=torch.float64), torch.Generator().manual_seed(0)).numpy()
    means = np.random.default_rng(0).normal(size=(k, 1, c, 2)) * 5  # per-observation offsets
    actions = eps.reshape(k, m, c, 2) + means
    r, s = fluctuation_stats(actions, (0, 1))
    assert r == pytest.approx(rho, abs=0.03)
    assert s == pytest.approx(0.3, rel=0.03)


def test_sequence_acf_slow_loop():
    x = np.random.default_rng(1).normal(size=(7, 5, 3))
    ref = []
    for i in range(7):
        for d in (0, 2):
            s = x[i, :, d] - x[i, :, d].mean()
            ref.append((s[1:] * s[:-1]).sum() / (s * s).sum())
    assert lag1_autocorrelation(x, (0, 2)) == pytest.approx(np.mean(ref))


def test_action_space_injection_follows_the_request_on_any_model():
    torch.manual_seed(0)
    groups = action_groups("pd_ee_delta_pose")
    model = TransformerFlow(
        FlowModelConfig(state_dim=4, action_dim=7, width=32, depth=1, heads=2, groups=groups.to_dict())
    )
    obs = Observation(state=torch.randn(3, 4))
    res = run_dilution(model, obs, 4, DilutionConfig(num_samples=400, num_obs=3, sigmas=(5.0,), rhos=(0.0, 0.9)))
    block = res["sigma"]["5.0"]
    # noise far above the model's own spread: the output carries the injected structure
    assert block["temporal"]["action"]["0.9"]["pos"] == pytest.approx(0.9, abs=0.05)
    assert block["temporal"]["action"]["0.0"]["rot"] == pytest.approx(0.0, abs=0.05)
    assert block["magnitude"]["action"]["pregrasp"]["grip"] == pytest.approx(5.0, rel=0.1)
    assert "rho_inj = 0.90" in format_tables(res)


def test_dilution_cli_on_a_trained_checkpoint(tmp_path, pushcube_demos):
    from structrl.sft import ModelSize, SFTConfig, train_sft

    ckpt = train_sft(SFTConfig(demos=str(pushcube_demos), out_dir=str(tmp_path / "sft"), steps=5, batch_size=16,
                               model=ModelSize(width=32, depth=1, heads=2)))  # fmt: skip
    out = tmp_path / "dil"
    r = subprocess.run([sys.executable, "-m", "services.cli", "dilution", "--checkpoint", str(ckpt), "--num-obs", "2",
                        "--num-samples", "8", "--sigmas", "0.2", "--out", str(out)],
                       capture_output=True, text=True, check=True)  # fmt: skip
    res = json.loads((out / "dilution.json").read_text())
    assert set(res["sigma"]) == {"0.2"} and res["task"] == "PushCube-v1"
    assert (out / "dilution.png").stat().st_size > 10_000
    assert "output range" in r.stdout
