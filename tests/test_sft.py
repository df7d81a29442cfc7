"""SFT on real demos: saves, resumes exactly after an interruption, rejects mismatched configs."""

from __future__ import annotations

import json

import pytest
import torch
from sft_runs import interrupted_sft

from structrl.checkpoint import CheckpointError, find_latest, load_checkpoint
from structrl.sft import ModelSize, SFTConfig, lr_factor, train_sft

TINY = ModelSize(width=32, depth=1, heads=2)


def _cfg(demos, out, **kw):
    base = dict(
        demos=str(demos), out_dir=str(out), steps=6, batch_size=16, checkpoint_every=3, warmup_steps=2, model=TINY
    )
    base.update(kw)
    return SFTConfig(**base)


def test_lr_schedule():
    cfg = SFTConfig(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1)
    assert lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(10, cfg) == pytest.approx(1.0)
    assert lr_factor(100, cfg) == pytest.approx(0.1)
    assert lr_factor(55, cfg) == pytest.approx(0.55)


def test_sft_saves_resumes_and_continues(tmp_path, pushcube_demos):
    straight = train_sft(_cfg(pushcube_demos, tmp_path / "a"))
    assert straight.name == "step_00000006"
    assert (tmp_path / "a" / "checkpoints" / "step_00000003").is_dir()

    interrupted_sft(_cfg(pushcube_demos, tmp_path / "b"), at_step=4)
    assert find_latest(tmp_path / "b" / "checkpoints").name == "step_00000003"
    steps_seen = []
    resumed = train_sft(_cfg(pushcube_demos, tmp_path / "b"), on_step=lambda p: steps_seen.append(p.step))
    assert steps_seen == [4, 5, 6]
    a, b = load_checkpoint(straight), load_checkpoint(resumed)
    assert a.step == b.step == 6
    for k in a.weights:
        torch.testing.assert_close(a.weights[k], b.weights[k], rtol=0, atol=0)

    # training moved the weights away from the initialisation at step 3
    first = load_checkpoint(tmp_path / "a" / "checkpoints" / "step_00000003")
    assert any(not torch.equal(first.weights[k], a.weights[k]) for k in a.weights)
    cfg = json.loads((straight / "config.json").read_text())
    assert cfg["policy"]["task"] == "PushCube-v1" and cfg["model"]["width"] == 32


def test_resume_with_another_architecture_is_refused(tmp_path, pushcube_demos):
    train_sft(_cfg(pushcube_demos, tmp_path / "c", steps=3))
    with pytest.raises(CheckpointError, match="model config"):
        train_sft(_cfg(pushcube_demos, tmp_path / "c", steps=6, model=ModelSize(width=64, depth=1, heads=2)))


def test_loading_weights_into_a_mismatched_model_names_the_tensors(tmp_path, pushcube_demos):
    from structrl.checkpoint import load_weights_strict
    from structrl.models import FlowModelConfig, TransformerFlow

    ckpt = load_checkpoint(train_sft(_cfg(pushcube_demos, tmp_path / "d", steps=3)))
    other = TransformerFlow(FlowModelConfig(state_dim=35, action_dim=7, width=32, depth=2, heads=2))
    with pytest.raises(CheckpointError, match=r"missing \['blocks.1"):
        load_weights_strict(other, ckpt.weights, source="x")
    bigger = TransformerFlow(FlowModelConfig(state_dim=36, action_dim=7, width=32, depth=1, heads=2))
    with pytest.raises(CheckpointError, match=r"shape mismatch state_proj\.0\.weight"):
        load_weights_strict(bigger, ckpt.weights, source="x")


def test_corrupt_checkpoint_is_rejected(tmp_path, pushcube_demos):
    path = train_sft(_cfg(pushcube_demos, tmp_path / "e", steps=3))
    (path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing")


def test_state_noise_augmentation_perturbs_the_states_the_model_sees(tmp_path, pushcube_demos, monkeypatch):
    from structrl.models import TransformerFlow

    seen: list[torch.Tensor] = []
    encode = TransformerFlow.encode

    def recording_encode(self, obs):
        seen.append(obs.state.detach().clone())
        return encode(self, obs)

    monkeypatch.setattr(TransformerFlow, "encode", recording_encode)
    train_sft(_cfg(pushcube_demos, tmp_path / "clean", steps=1, batch_size=64))
    train_sft(_cfg(pushcube_demos, tmp_path / "noisy", steps=1, batch_size=64, obs_noise=0.5))
    clean, noisy = seen
    # the first step draws the same minibatch in both runs; the difference is the added noise
    z = (noisy - clean) / 0.5
    assert abs(z.mean().item()) < 0.1 and abs(z.std().item() - 1) < 0.1
    with pytest.raises(ValueError, match="obs_noise"):
        SFTConfig(obs_noise=-0.1)
