"""`structrl sft --init-from CKPT`: SFT of a pi0 / pi0.5 that starts from an existing checkpoint (one
imported from a peer's layout, or one of ours) instead of a preset's random weights. The model
starts at the checkpoint's weights exactly, takes the demos' widths, cameras (mapped) and
statistics, trains, resumes from its own latest checkpoint before the init, and loads in the
agent and `structrl eval`; every mismatch is one line with exit status 2 and nothing written."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from sft_runs import interrupted_sft
from vla_checkpoints import TINY_IMPORT, peer_vla_checkpoint, tiny_vla_checkpoint
from vla_demos import synthetic_image_demos

from services.cli import main
from structrl.agent import Agent
from structrl.checkpoint import find_latest, load_checkpoint
from structrl.data.dataset import load_demos
from structrl.envs import TASK_INSTRUCTIONS
from structrl.models.registry import family_of
from structrl.models.vla.importer import import_checkpoint
from structrl.sft import SFTConfig, build_sft_model, load_init, load_sft_data, train_sft

SIZE = 64  # the tiny presets' image side, and so the imported checkpoints'
THEIRS = ("base_0_rgb", "left_wrist_0_rgb")  # openpi's names for the base and a wrist camera
CAMERA_MAP = ("base=base_0_rgb", "hand=left_wrist_0_rgb")


def _import(root, layout="openpi", family="pi0", cameras=THEIRS, **kw):
    peer = peer_vla_checkpoint(root / f"{layout}-{family}", layout, family=family, cameras=cameras, **kw)
    out = import_checkpoint(layout, root / f"{layout}-{family}", root / f"imported-{layout}-{family}",
                            options=replace(TINY_IMPORT, cameras=cameras), task="unspecified")  # fmt: skip
    return peer, out


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("init")
    _, imported = _import(root, instructions=(TASK_INSTRUCTIONS["PushCube-v1"],))  # a vocabulary of one task
    demos = synthetic_image_demos(root / "push", cameras=("base", "hand"), image_size=SIZE, state_dim=25)
    return imported, demos


def _cfg(imported, demos, out, **kw) -> SFTConfig:
    base = dict(demos=(str(demos),), init_from=str(imported), camera_map=CAMERA_MAP, out_dir=str(out), steps=4,
                batch_size=4, checkpoint_every=2, warmup_steps=1, lr=1e-4)  # fmt: skip
    return SFTConfig(**{**base, **kw})


def _vlm(weights):
    return {k: v for k, v in weights.items() if k.startswith("paligemma.")}


@pytest.mark.parametrize(("layout", "family"), [("openpi", "pi0"), ("lerobot", "pi05")])
def test_the_model_starts_at_the_checkpoints_weights_with_the_demos_widths(tmp_path, layout, family):
    cameras = THEIRS if layout == "openpi" else ("base", "wrist")
    peer, imported = _import(tmp_path, layout, family, cameras=cameras)
    moved = tmp_path / "moved"
    shutil.move(imported, moved)  # its tokenizer.json is found in its own tokenizer/ once it moved
    demos = synthetic_image_demos(tmp_path / "push", cameras=("base", "hand"), image_size=SIZE, state_dim=25)
    camera_map = CAMERA_MAP if layout == "openpi" else ("hand=wrist",)
    cfg = _cfg(moved, demos, tmp_path / "out", camera_map=camera_map)
    init = load_init(cfg)
    model = build_sft_model(cfg, load_sft_data(cfg, chunk_size=init.config.chunk_size), init)
    # nothing re-initialised: every tensor is the peer's
    own = peer.state_dict()
    assert model.state_dict().keys() == own.keys()
    for name, t in model.state_dict().items():
        torch.testing.assert_close(t, own[name], rtol=0, atol=0, msg=name)
    c, theirs = model.config, init.config
    assert family_of(model) == family
    assert (theirs.action_dim, theirs.state_dim) == (7, 8)  # the checkpoint's own task
    assert (c.action_dim, c.state_dim, c.padded_action_dim, c.max_state_dim) == (7, 25, 32, 32)  # the demos'
    assert c.cameras == ("base", "hand")  # the demos' names, in the checkpoint's prefix order
    assert (c.chunk_size, c.vision, c.vlm, c.expert, c.vocab_size) == (theirs.chunk_size, theirs.vision, theirs.vlm,
                                                                      theirs.expert, theirs.vocab_size)  # fmt: skip
    assert c.tokenizer == {**theirs.tokenizer, "path": str((moved / "tokenizer" / "tokenizer.json").resolve())}
    assert c.freeze_vlm and c.action_groups.grip == (6,)
    assert not (tmp_path / "out").exists()  # building writes nothing


def test_sft_from_an_imported_checkpoint_then_the_agent_and_eval(setup, tmp_path, capsys):
    imported, demos = setup
    start = load_checkpoint(imported)
    out = tmp_path / "sft"
    main(["sft", "--init-from", str(imported), "--camera-map", *CAMERA_MAP, "--demos", str(demos), "--steps", "2",
          "--batch-size", "4", "--warmup-steps", "1", "--checkpoint-every", "2", "--lr", "1e-4",
          "--out-dir", str(out)])  # fmt: skip
    ckpt = load_checkpoint(out / "checkpoints" / "latest")
    assert ckpt.step == 2 and ckpt.family == "pi0" and ckpt.policy.task == "PushCube-v1"
    assert ckpt.policy.denoise_steps == start.policy.denoise_steps == 10  # openpi's T, kept
    assert ckpt.model_config.cameras == ("base", "hand") and ckpt.model_config.state_dim == 25
    extra = ckpt.extra
    assert extra["init_from"]["path"] == str(start.path) and extra["init_from"]["imported"]["from"] == "openpi"
    assert extra["init_from"]["camera_map"] == {"base": "base_0_rgb", "hand": "left_wrist_0_rgb"}
    assert extra["sft"]["policy"] is None
    # the demos' statistics, not the checkpoint's
    stats = load_demos(demos).stats
    np.testing.assert_allclose(ckpt.stats.obs_mean, stats.obs_mean)
    assert ckpt.stats.obs_dim == 25 and start.stats.obs_dim == 8
    # the frozen VLM is the imported one bit for bit; the expert moved, by Adam's ~lr per step, from
    # the imported weights (a fresh initialisation would be ~0.05 away)
    for k, v in _vlm(start.weights).items():
        assert torch.equal(ckpt.weights[k], v), k
    trained = [k for k in start.weights if not k.startswith("paligemma.")]
    gaps = [(ckpt.weights[k] - start.weights[k]).abs().max().item() for k in trained]
    assert 0 < max(gaps) < 1e-3, max(gaps)
    # the trained checkpoint acts as an agent and in `structrl eval` on rendered cameras
    agent = Agent.from_checkpoint(ckpt)
    rng = np.random.default_rng(0)
    frames = {c: rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8) for c in ("base", "hand")}
    obs = {"state": rng.normal(size=(2, 25)).astype(np.float32), "prompt": TASK_INSTRUCTIONS["PushCube-v1"],
           "images": frames}  # fmt: skip
    chunk, _ = agent.act(obs)
    assert chunk.shape == (2, 5, 7) and np.isfinite(chunk).all()
    report = tmp_path / "eval.json"
    main(["eval", "--checkpoint", str(out / "checkpoints" / "latest"), "--episodes", "1", "--max-episode-steps", "5",
          "--out", str(report)])  # fmt: skip
    result = json.loads(report.read_text())
    assert result["task"] == "PushCube-v1" and result["env_steps"] == 5


def test_train_vlm_trains_the_vlm_of_the_checkpoint(setup, tmp_path):
    imported, demos = setup
    start = load_checkpoint(imported)
    ckpt = load_checkpoint(train_sft(_cfg(imported, demos, tmp_path / "out", steps=1, train_vlm=True)))
    assert not ckpt.model_config.freeze_vlm
    assert any(not torch.equal(ckpt.weights[k], v) for k, v in _vlm(start.weights).items())


def test_a_resumed_run_continues_from_its_own_checkpoint_not_the_init(setup, tmp_path):
    """Resuming loads the run's own checkpoint and never reads the init's weights: with the init's
    model.safetensors made unreadable after the first run, the run resumes to the weights of one
    that was never interrupted, while a new run from that init fails on the file."""
    imported, demos = setup
    straight = load_checkpoint(train_sft(_cfg(imported, demos, tmp_path / "a")))

    init = shutil.copytree(imported, tmp_path / "init")
    interrupted_sft(_cfg(init, demos, tmp_path / "b"), at_step=3)
    assert find_latest(tmp_path / "b" / "checkpoints").name == "step_00000002"
    (init / "model.safetensors").write_bytes(b"not safetensors")
    resumed = load_checkpoint(train_sft(_cfg(init, demos, tmp_path / "b")))
    assert resumed.step == straight.step == 4
    for k, v in straight.weights.items():
        torch.testing.assert_close(resumed.weights[k], v, rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match=r"model.safetensors cannot be read"):
        train_sft(_cfg(init, demos, tmp_path / "c"))
    # a run of another config in that directory is not resumed into
    with pytest.raises(ValueError, match="cannot resume from"):
        train_sft(_cfg(imported, demos, tmp_path / "b", steps=6, train_vlm=True))


def test_the_init_holds_no_tensors_once_they_are_in_the_model(setup, tmp_path):
    """`load_init` reads the checkpoint's config only; its weights are read when the model is
    built and are the model's alone afterwards (the init keeps no reference to them)."""
    imported, demos = setup
    cfg = _cfg(imported, demos, tmp_path / "out")
    init = load_init(cfg)
    assert not init.ckpt.weights and not init.ckpt.extra_weights
    model = build_sft_model(cfg, load_sft_data(cfg, chunk_size=init.config.chunk_size), init)
    assert not init.ckpt.weights
    for k, v in load_checkpoint(imported).weights.items():
        assert torch.equal(model.state_dict()[k], v), k


def test_our_own_sft_and_agent_checkpoints_start_a_run(tmp_path):
    """A tiny pi0.5 of ours (its word tokenizer), then that run's SFT checkpoint (named by its
    checkpoints directory), then an agent (PPO) checkpoint with its heads, each as --init-from."""
    demos = synthetic_image_demos(tmp_path / "push", cameras=("base",), image_size=SIZE, state_dim=25)
    first = tiny_vla_checkpoint(tmp_path / "tiny", family="pi05", state_dim=25)
    cfg = dict(demos=(str(demos),), steps=1, batch_size=4, warmup_steps=1)
    one = load_checkpoint(train_sft(SFTConfig(init_from=str(first), out_dir=str(tmp_path / "one"), **cfg)))
    assert one.family == "pi05" and one.policy.denoise_steps == 3 and one.model_config.tokenizer["kind"] == "words"
    assert one.extra["state_norm"] == "quantiles"  # the init's family says how the state is normalised
    two = load_checkpoint(train_sft(SFTConfig(init_from=str(tmp_path / "one" / "checkpoints"),
                                              out_dir=str(tmp_path / "two"), denoise_steps=5, **cfg)))  # fmt: skip
    assert two.extra["init_from"]["path"] == str(one.path) and two.policy.denoise_steps == 5
    agent = Agent.from_checkpoint(two).save(tmp_path / "agent", step=7)
    three = load_checkpoint(train_sft(SFTConfig(init_from=str(agent), out_dir=str(tmp_path / "three"), **cfg)))
    assert three.extra["init_from"]["step"] == 7 and not three.extra_weights  # the heads stay behind


def test_mismatches_are_one_line_exit_status_2_and_nothing_written(setup, tmp_path, capsys):
    imported, demos = setup
    small = synthetic_image_demos(tmp_path / "small", cameras=("base", "hand"), image_size=32, state_dim=25)
    wide = synthetic_image_demos(tmp_path / "wide", cameras=("base", "hand"), image_size=SIZE, state_dim=40)
    one = synthetic_image_demos(tmp_path / "one", cameras=("base",), image_size=SIZE, state_dim=25)
    stack = synthetic_image_demos(tmp_path / "stack", task="StackCube-v1", cameras=("base", "hand"), image_size=SIZE,
                                  state_dim=25)  # fmt: skip
    state_ckpt = tmp_path / "state-sft"
    main(["sft", "--demos", str(synthetic_image_demos(tmp_path / "s", state_dim=25)), "--steps", "1",
          "--batch-size", "4", "--warmup-steps", "1", "--model.width", "16", "--model.depth", "1",
          "--out-dir", str(state_ckpt)])  # fmt: skip
    flag = f"--init-from {imported}"
    stack_prompt = TASK_INSTRUCTIONS["StackCube-v1"]
    cases = [
        (["--policy", "pi0-tiny"], "SFTConfig.policy: --init-from builds the model from its checkpoint (family, sizes "
                                   "and weights); leave --policy pi0-tiny out"),
        (["--chunk-size", "4"], f"SFTConfig.chunk_size: {flag} has chunk_size 5, not 4 (leave --chunk-size out, or "
                                "import the checkpoint with --chunk-size)"),
        (["--image-size", "32"], f"SFTConfig.image_size: {flag} reads 64 px images (its vision tower's size), not 32"),
        (["--demos", str(small)], f"SFTConfig.demos: {flag} reads 64 px images, the demos are 32 px: record them "
                                  "with --image-size 64"),
        (["--demos", str(wide)], f"SFTConfig.demos: the demos' state_dim 40 is over {flag}'s max_state_dim 32"),
        (["--camera-map"], f"SFTConfig.camera_map: {flag} reads cameras ['base_0_rgb', 'left_wrist_0_rgb'], the "
                           "demos record ['base', 'hand']; map each with --camera-map DEMO=CHECKPOINT (e.g. "
                           "base=base_0_rgb hand=left_wrist_0_rgb), or leave a checkpoint camera out at import "
                           "(structrl import-checkpoint --cameras)"),
        (["--demos", str(one), "--camera-map", "base=base_0_rgb"],
         f"SFTConfig.camera_map: {flag} reads cameras ['base_0_rgb', 'left_wrist_0_rgb'], the demos record ['base'] "
         "(mapped: ['base_0_rgb']); map each with --camera-map DEMO=CHECKPOINT, or leave a checkpoint camera out at "
         "import (structrl import-checkpoint --cameras)"),
        (["--camera-map", "wrist=left_wrist_0_rgb"],
         "SFTConfig.camera_map maps ['wrist'], which the demos do not record (they record ['base', 'hand'])"),
        (["--camera-map", "base"], "SFTConfig.camera_map: 'base' is not DEMO_CAMERA=CHECKPOINT_CAMERA"),
        (["--demos", str(stack)], f"StackCube-v1's instruction {stack_prompt!r}: prompt piece 'stack' is not in the "
                                  "tokenizer's vocabulary"),
        (["--init-from", str(tmp_path / "nowhere")], f"checkpoint not found: {tmp_path / 'nowhere'}"),
        (["--init-from", str(state_ckpt / "checkpoints")],
         f"--init-from {state_ckpt / 'checkpoints'} is a transformer_flow checkpoint; --init-from starts a pi0 / "
         "pi0.5 (pi0, pi05) from its weights"),
    ]  # fmt: skip
    for i, (args, message) in enumerate(cases):
        out = tmp_path / f"out{i}"
        argv = ["sft", "--init-from", str(imported), "--demos", str(demos), "--camera-map", *CAMERA_MAP, "--steps", "1",
                "--out-dir", str(out), *args]  # fmt: skip
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err
        assert exit_.value.code == 2, (args, err)
        assert err.splitlines() == [f"structrl sft: error: {message}"], (args, err)
        assert not out.exists(), args
    with pytest.raises(ValueError, match=r"SFTConfig\.camera_map maps the demos' cameras to --init-from's"):
        SFTConfig(camera_map=CAMERA_MAP)
