"""SFT of a pi0 / pi0.5 on image demos: `load_demos` reads the frames and the instruction, a
multi-task run pads each task's state and keeps its statistics, pi0.5's state is normalised by
its quantiles onto [-1, 1], the trained model reads the prompt, `structrl sft --policy pi0-tiny`
then `structrl eval` run end to end on real ManiSkill renders, and bad input is one line with
exit status 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from sft_runs import interrupted_sft
from vla_demos import synthetic_image_demos

from structrl.checkpoint import find_latest, load_checkpoint
from structrl.data.dataset import IMAGES_GROUP, load_demos, make_chunk_batch
from structrl.data.demos import DemoConfig, generate_demos
from structrl.data.normalize import STD_FLOOR, NormStats, quantile_stats
from structrl.envs import TASK_INSTRUCTIONS
from structrl.models.vla import preprocess_images
from structrl.models.vla.prompt import discretize_state
from structrl.policy import FlowPolicy
from structrl.sft import SFTConfig, load_sft_data, state_norm_of, train_sft

STRUCTRL = Path(sys.executable).parent / "structrl"
PUSH, PICK = TASK_INSTRUCTIONS["PushCube-v1"], TASK_INSTRUCTIONS["PickCube-v1"]
SIZE = 16  # pi0-tiny's 16 px patches: one image token per camera


@pytest.fixture(scope="module")
def rgb_demos(tmp_path_factory) -> Path:
    """One real motion-planned PushCube-v1 demo with the base and the hand (wrist) camera."""
    cfg = DemoConfig(task="PushCube-v1", num_demos=1, seed=0, cameras=("base", "hand"), image_size=SIZE)
    return generate_demos(cfg, tmp_path_factory.mktemp("demos") / "push-rgb")


def _sft(demos, out, **kw) -> SFTConfig:
    base = dict(demos=tuple(str(d) for d in demos), out_dir=str(out), policy="pi0-tiny", image_size=SIZE, steps=4,
                batch_size=8, checkpoint_every=2, warmup_steps=1)  # fmt: skip
    return SFTConfig(**{**base, **kw})


def _structrl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(STRUCTRL), *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "1"})  # fmt: skip


def test_load_demos_round_trips_the_frames_and_the_instruction(rgb_demos):
    demos = load_demos(rgb_demos)
    assert demos.cameras == ("base", "hand") and demos.image_size == SIZE and demos.has_images
    assert demos.instruction == PUSH
    traj = demos.trajectories[0]
    with h5py.File(rgb_demos / "trajectory.h5", "r") as f:
        for camera in ("base", "hand"):
            np.testing.assert_array_equal(traj.images[camera], f[f"traj_0/{IMAGES_GROUP}/{camera}"][:])
    steps = len(traj.actions)
    assert traj.images["base"].shape == (steps + 1, SIZE, SIZE, 3) and traj.images["base"].dtype == np.uint8
    batch = make_chunk_batch(demos, chunk_size=5)
    assert len(batch) == steps and set(batch.images) == {"base", "hand"}
    # pair t holds the frames of step t beside the state of step t
    for camera in ("base", "hand"):
        np.testing.assert_array_equal(batch.images[camera], traj.images[camera][:steps])
    np.testing.assert_allclose(batch.obs, (traj.obs[:steps] - demos.stats.obs_mean) / demos.stats.obs_std, atol=1e-5)
    assert batch.prompts.tolist() == [PUSH] * steps
    state_only = load_demos(rgb_demos, images=False)
    assert state_only.trajectories[0].images is None
    np.testing.assert_array_equal(state_only.trajectories[0].obs, traj.obs)


def test_state_demos_load_as_before(pushcube_demos):
    demos = load_demos(pushcube_demos)
    assert demos.cameras == () and not demos.has_images and demos.instruction is None
    batch = make_chunk_batch(demos, chunk_size=5)
    assert batch.images is None and batch.prompts is None
    assert len(batch) == demos.num_steps


def test_tasks_are_normalised_each_with_its_own_statistics_and_padded(tmp_path):
    push = synthetic_image_demos(tmp_path / "push", task="PushCube-v1", state_dim=25, seed=1)
    pick = synthetic_image_demos(tmp_path / "pick", task="PickCube-v1", state_dim=29, seed=2)
    data = load_sft_data(_sft([push, pick], tmp_path / "out"))
    assert data.state_dim == 29 and [t.task for t in data.tasks] == ["PushCube-v1", "PickCube-v1"]
    n_push = load_demos(push).num_steps
    for rows, path, width in ((slice(0, n_push), push, 25), (slice(n_push, None), pick, 29)):
        demos = load_demos(path)
        obs = np.concatenate([t.obs[: len(t.actions)] for t in demos.trajectories])
        stats = json.loads((path / "stats.json").read_text())  # the task's own statistics
        expected = (obs - np.array(stats["obs_mean"])) / np.array(stats["obs_std"])
        np.testing.assert_allclose(data.batch.obs[rows, :width], expected, atol=1e-5)
        assert not data.batch.obs[rows, width:].any()  # zero-padded after the task's own dims
        assert data.batch.prompts[rows].tolist() == [demos.instruction] * len(obs)
        frames = np.concatenate([t.images["base"][: len(t.actions)] for t in demos.trajectories])
        np.testing.assert_array_equal(data.batch.images["base"][rows], frames)


def test_quantile_stats_are_the_peers_quantile_normalisation():
    """(x - mean) / std with `quantile_stats` is openpi's / LeRobot's 2 (x - q01) / (q99 - q01) - 1,
    with q01 / q99 numpy's percentiles; a constant dimension sits at 0 with the std floor."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=(500, 1)) * 3 + 1, rng.exponential(size=(500, 1)),
                        rng.uniform(-5, 5, size=(500, 1)), np.full((500, 1), 0.7)], axis=1)  # fmt: skip
    q01, q99 = np.percentile(x, 1, axis=0), np.percentile(x, 99, axis=0)
    mean, std = quantile_stats(x)
    stats = NormStats(mean, std, np.zeros(1), np.ones(1))
    y = rng.normal(size=(50, 4)) * 2
    reference = 2 * (y[:, :3] - q01[:3]) / (q99[:3] - q01[:3]) - 1
    np.testing.assert_allclose(stats.normalize_obs(y)[:, :3], np.clip(reference, -10, 10), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats.normalize_obs(np.stack([q01, q99]))[:, :3], [[-1] * 3, [1] * 3], atol=1e-5)
    assert mean[3] == pytest.approx(0.7) and std[3] == STD_FLOOR
    np.testing.assert_allclose(stats.normalize_obs(np.full((1, 4), 0.7))[:, 3], 0, atol=1e-4)


def test_pi05_sft_puts_the_demos_states_onto_minus_one_one(tmp_path):
    """pi0.5 reads its state as 256 bins over [-1, 1] in the prompt: its SFT checkpoint takes each
    task's 1st and 99th state percentiles to -1 and 1, so the demos' states between them stay off
    the end bins (a z-score would put a third of normal data there); the actions keep --action-norm's
    statistics, and pi0 keeps the z-score."""
    push = synthetic_image_demos(tmp_path / "push", task="PushCube-v1", state_dim=25, seed=1, num=4)
    pick = synthetic_image_demos(tmp_path / "pick", task="PickCube-v1", state_dim=29, seed=2, num=4)
    ckpt = load_checkpoint(train_sft(_sft([push, pick], tmp_path / "sft", policy="pi05-tiny", steps=1)))
    assert ckpt.family == "pi05" and ckpt.extra["state_norm"] == "quantiles"
    assert (state_norm_of("pi05"), state_norm_of("pi0"), state_norm_of("transformer_flow")) == (
        "quantiles", "zscore", "zscore")  # fmt: skip
    for task, path in (("PushCube-v1", push), ("PickCube-v1", pick)):
        stats = ckpt.for_task(task).stats
        demos = load_demos(path)
        obs = np.concatenate([t.obs[: len(t.actions)] for t in demos.trajectories])
        q01, q99 = np.quantile(obs, 0.01, axis=0), np.quantile(obs, 0.99, axis=0)
        np.testing.assert_allclose(stats.normalize_obs(np.stack([q01, q99])), np.stack([-np.ones_like(q01),
                                   np.ones_like(q99)]), atol=1e-5)  # fmt: skip
        inside = (obs >= q01) & (obs <= q99)
        z = stats.normalize_obs(obs)
        assert (np.abs(z[inside]) <= 1 + 1e-5).all() and inside.mean() > 0.95
        bins = discretize_state(z[inside])
        assert np.isin(bins, (0, 255)).mean() < 0.01
        recorded = json.loads((path / "stats.json").read_text())  # the demos' z-score statistics
        np.testing.assert_allclose(stats.act_mean, recorded["act_mean"], atol=1e-6)
        np.testing.assert_allclose(stats.act_std, recorded["act_std"], atol=1e-6)
        assert np.isin(discretize_state(np.clip((obs - recorded["obs_mean"]) / recorded["obs_std"], -10, 10)),
                       (0, 255)).mean() > 0.2  # fmt: skip
    zscored = load_sft_data(_sft([push], tmp_path / "pi0"))  # what pi0 (and the default) reads
    recorded = json.loads((push / "stats.json").read_text())
    np.testing.assert_allclose(zscored.tasks[0].stats.obs_std, recorded["obs_std"], atol=1e-6)


def test_a_multi_task_checkpoint_acts_on_each_task_with_its_statistics(tmp_path):
    push = synthetic_image_demos(tmp_path / "push", task="PushCube-v1", state_dim=25, seed=1)
    pick = synthetic_image_demos(tmp_path / "pick", task="PickCube-v1", state_dim=29, seed=2)
    ckpt = load_checkpoint(train_sft(_sft([push, pick], tmp_path / "sft", steps=2)))
    assert ckpt.family == "pi0" and ckpt.tasks == ("PushCube-v1", "PickCube-v1")
    assert ckpt.model_config.state_dim == 29 and ckpt.model_config.cameras == ("base",)
    assert ckpt.policy.task == "PushCube-v1" and ckpt.stats.obs_dim == 25 and ckpt.policy.obs_mode == "rgb"
    assert json.loads((ckpt.path / "config.json").read_text())["extra"]["sft"]["policy"] == "pi0-tiny"
    rng = np.random.default_rng(0)
    images = {"base": rng.integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)}
    for task, width in (("PushCube-v1", 25), ("PickCube-v1", 29)):
        policy = FlowPolicy.from_checkpoint(ckpt.for_task(task))
        spec = policy.env_spec()
        assert (spec.task, spec.obs_mode, spec.cameras, spec.image_size) == (task, "rgb", ("base",), SIZE)
        state = rng.normal(size=(3, width)).astype(np.float32)
        obs = policy.observation({"state": state, "images": images, "prompt": TASK_INSTRUCTIONS[task]})
        # the reference: the task's own z-score, then zeros up to the model's width
        z = np.clip((state - policy.stats.obs_mean) / policy.stats.obs_std, -10, 10)
        np.testing.assert_allclose(obs.state.numpy(), np.pad(z, ((0, 0), (0, 29 - width))), atol=1e-5)
        chunk = policy.act({"state": state, "images": images, "prompt": TASK_INSTRUCTIONS[task]})
        assert chunk.shape == (3, 5, 7) and np.isfinite(chunk).all()
    with pytest.raises(ValueError, match="trained on PushCube-v1, PickCube-v1, not StackCube-v1"):
        ckpt.for_task("StackCube-v1")


def test_the_trained_multi_task_model_reads_the_instruction(tmp_path):
    """Two tasks with the same states and frames (one seed) whose actions differ only by task
    (+0.5 / -0.5 in every dim): only the prompt can tell the model which to give."""
    push = synthetic_image_demos(tmp_path / "push", task="PushCube-v1", action=0.5, seed=0)
    pick = synthetic_image_demos(tmp_path / "pick", task="PickCube-v1", action=-0.5, seed=0)
    # in controller units: z-scored per task, each task's constant action would be its own
    # statistics' mean, and the prompt would have nothing left to tell
    ckpt = train_sft(_sft([push, pick], tmp_path / "sft", steps=300, batch_size=16, checkpoint_every=300,
                          warmup_steps=10, lr=1e-3, action_norm="none"))  # fmt: skip
    policy = FlowPolicy.from_checkpoint(ckpt)
    rng = np.random.default_rng(7)  # observations from the demos' distribution, none of the demos'
    obs = {"state": rng.normal(size=(4, 25)).astype(np.float32),
           "images": {"base": rng.integers(0, 256, (4, SIZE, SIZE, 3), dtype=np.uint8)}}  # fmt: skip

    def chunk(prompt: str, seed: int = 0) -> np.ndarray:
        return policy.act({**obs, "prompt": prompt}, generator=torch.Generator().manual_seed(seed))

    a, b = chunk(PUSH), chunk(PICK)  # the same observation and x1, the prompt swapped
    assert abs(a.mean() - 0.5) < 0.25 and abs(b.mean() + 0.5) < 0.25, (a.mean(), b.mean())
    swapped = np.abs(a - b).mean()
    assert swapped > 0.5
    # the gap is the prompt's, not the draw's: another x1 with the same prompt moves the chunk far less
    assert np.abs(a - chunk(PUSH, seed=1)).mean() < swapped / 3


def test_vla_sft_resumes_to_the_same_weights(tmp_path):
    demos = synthetic_image_demos(tmp_path / "push", state_dim=25)
    straight = load_checkpoint(train_sft(_sft([demos], tmp_path / "a")))

    interrupted_sft(_sft([demos], tmp_path / "b"), at_step=3)
    assert find_latest(tmp_path / "b" / "checkpoints").name == "step_00000002"
    resumed = load_checkpoint(train_sft(_sft([demos], tmp_path / "b")))
    assert resumed.step == straight.step == 4
    for k, v in straight.weights.items():
        torch.testing.assert_close(resumed.weights[k], v, rtol=0, atol=0)
    trained = [k for k, v in straight.weights.items() if not k.startswith("paligemma.")]
    first = load_checkpoint(tmp_path / "a" / "checkpoints" / "step_00000002")
    assert any(not torch.equal(first.weights[k], straight.weights[k]) for k in trained)
    # the frozen VLM stays at its initialisation
    assert all(torch.equal(first.weights[k], v) for k, v in straight.weights.items() if k.startswith("paligemma."))


def test_sft_pi0_tiny_then_eval_on_rendered_cameras(rgb_demos, tmp_path):
    """The two commands as `structrl` runs them (`services.cli.main`), in this process: its
    renderer is already up from recording the demos, which a fresh process pays for again."""
    from services.cli import main

    out = tmp_path / "sft"
    main(["sft", "--policy", "pi0-tiny", "--demos", str(rgb_demos), "--image-size", str(SIZE), "--steps", "3",
          "--batch-size", "8", "--warmup-steps", "1", "--checkpoint-every", "3", "--out-dir", str(out)])  # fmt: skip
    ckpt = load_checkpoint(out / "checkpoints" / "latest")
    assert ckpt.family == "pi0" and ckpt.model_config.cameras == ("base", "hand")
    assert ckpt.model_config.vision.image_size == SIZE and ckpt.policy.obs_mode == "rgb"
    # the registry builds it again, and its preprocessing takes the demos' frames as they are
    model = ckpt.build_model()
    frames = torch.from_numpy(load_demos(rgb_demos).trajectories[0].images["base"][:2])
    assert preprocess_images(frames, model.image_size).shape == (2, 3, SIZE, SIZE)
    report_path = tmp_path / "eval.json"
    main(["eval", "--checkpoint", str(out / "checkpoints" / "latest"), "--episodes", "1", "--max-episode-steps", "10",
          "--out", str(report_path)])  # fmt: skip
    report = json.loads(report_path.read_text())
    assert report["task"] == "PushCube-v1" and report["num_episodes"] == 1 and report["env_steps"] == 10


def test_bad_input_is_one_line_exit_status_2_and_nothing_written(tmp_path, pushcube_demos):
    base = synthetic_image_demos(tmp_path / "base", cameras=("base",))
    both = synthetic_image_demos(tmp_path / "both", task="PickCube-v1", cameras=("base", "hand"))
    small = synthetic_image_demos(tmp_path / "small", task="PickCube-v1", image_size=32)
    cases = [
        (["--demos", str(pushcube_demos)], f"--policy pi0-tiny reads camera images; {pushcube_demos} records none "
                                           "(record them with `structrl demos --cameras base hand --image-size 64`)"),
        (["--demos", str(base), str(both)], f"SFTConfig.demos: {both} records cameras ['base', 'hand'], {base} "
                                            "['base']; every directory must record the same cameras"),
        (["--demos", str(base), str(small), "--image-size", "16"],
         f"SFTConfig.demos: {small} records 32 px images, {base} 16 px; every directory must record one image size"),
        (["--demos", str(base)], "--policy pi0-tiny reads 64 px images, the demos are 16 px: record them with "
                                 "--image-size 64, or pass --image-size 16"),
    ]  # fmt: skip
    for i, (args, message) in enumerate(cases):
        out = tmp_path / f"out{i}"
        r = _structrl("sft", "--policy", "pi0-tiny", "--steps", "2", "--out-dir", str(out), *args)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.splitlines() == [f"structrl sft: error: {message}"], r.stderr
        assert not out.exists()
    # the small decoder reads no instruction, so one task only
    with pytest.raises(ValueError, match="several demo directories train a multi-task VLA"):
        SFTConfig(demos=(str(base), str(both)))
    with pytest.raises(ValueError, match=r"SFTConfig\.policy must be transformer_flow or a VLA preset"):
        SFTConfig(policy="pi1")
