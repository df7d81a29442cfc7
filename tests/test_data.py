"""Demonstrations on real ManiSkill: generation, determinism, atomic output, loading, padding."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from structrl.data import DemoFileError, NormStats, Trajectory, chunk_pairs, load_demos, make_chunk_batch
from structrl.data.demos import DemoConfig, generate_demos


def slow_chunk_pairs(trajs, c):
    obs, chunks, masks = [], [], []
    for tr in trajs:
        n = len(tr.actions)
        for t in range(n):
            obs.append(tr.obs[t])
            chunk, mask = [], []
            for k in range(c):
                chunk.append(tr.actions[min(t + k, n - 1)])
                mask.append(t + k >= n)
            chunks.append(chunk)
            masks.append(mask)
    return np.array(obs), np.array(chunks), np.array(masks)


@pytest.mark.parametrize("c", [1, 3, 5, 12])
def test_chunk_pairs_match_a_slow_loop(c):
    rng = np.random.default_rng(c)
    trajs = [Trajectory(obs=rng.normal(size=(n + 1, 4)), actions=rng.normal(size=(n, 2))) for n in (1, 4, 9)]
    for fast, slow in zip(chunk_pairs(trajs, c), slow_chunk_pairs(trajs, c), strict=True):
        np.testing.assert_array_equal(fast, slow)


def test_padding_at_the_episode_end():
    tr = Trajectory(obs=np.zeros((4, 1)), actions=np.array([[1.0], [2.0], [3.0]]))
    _, chunks, mask = chunk_pairs([tr], 4)
    np.testing.assert_array_equal(chunks[2, :, 0], [3, 3, 3, 3])
    np.testing.assert_array_equal(mask[1], [False, False, True, True])


def test_norm_stats_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    obs, act = rng.normal(3, 2, size=(500, 6)), rng.normal(-1, 0.5, size=(500, 7))
    stats = NormStats.fit(obs, act)
    np.testing.assert_allclose(stats.normalize_obs(obs).mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(stats.unnormalize_action(stats.normalize_action(act)), act, rtol=1e-5, atol=1e-5)
    stats.save(tmp_path / "s.json")
    np.testing.assert_array_equal(NormStats.load(tmp_path / "s.json").obs_std, stats.obs_std)


def test_generated_demos_succeed_and_load(pushcube_demos):
    manifest = json.loads((pushcube_demos / "manifest.json").read_text())
    assert manifest["num_demos"] == 3
    demos = load_demos(pushcube_demos)
    assert demos.task == "PushCube-v1" and demos.control_mode == "pd_ee_delta_pose"
    assert len(demos.trajectories) == 3
    for tr in demos.trajectories:
        assert tr.success[-1] and not tr.success[:-1].any()  # ends at the first success
        assert tr.actions.shape[1] == 7 and len(tr.obs) == len(tr.actions) + 1
        assert np.abs(tr.actions).max() <= 1.0 + 1e-6
    batch = make_chunk_batch(demos, 5)
    assert batch.obs.shape[0] == demos.num_steps == batch.chunks.shape[0]
    assert batch.pad_mask.sum() == 3 * (1 + 2 + 3 + 4)


def test_demos_replay_to_success_in_the_training_env(pushcube_demos):
    """The stored ee-delta actions, executed open-loop from the stored seed, solve the task."""
    from structrl.envs import ChunkedEnv, EnvSpec

    meta = json.loads((pushcube_demos / "trajectory.json").read_text())
    demos = load_demos(pushcube_demos)
    with ChunkedEnv(EnvSpec(task="PushCube-v1")) as env:
        ep, tr = meta["episodes"][0], demos.trajectories[0]
        obs = env.reset(ep["reset_kwargs"]["seed"])
        np.testing.assert_allclose(obs["state"][0], tr.obs[0], atol=1e-5)
        res = env.step_chunk(tr.actions)
    assert res.success_once[0]


def test_generation_is_deterministic_by_seed(tmp_path, pushcube_demos):
    again = generate_demos(DemoConfig(task="PushCube-v1", num_demos=3, seed=0, workers=2), tmp_path / "again")
    with h5py.File(pushcube_demos / "trajectory.h5") as a, h5py.File(again / "trajectory.h5") as b:
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k]["actions"][:], b[k]["actions"][:])
            np.testing.assert_array_equal(a[k]["obs"][:], b[k]["obs"][:])


def test_demos_of_another_config_are_not_replaced(tmp_path, pushcube_demos):
    import shutil

    out = Path(shutil.copytree(pushcube_demos, tmp_path / "demos"))
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    with pytest.raises(FileExistsError, match=r"num_demos: 3 there, 2 here.*seed: 0 there, 5 here"):
        generate_demos(DemoConfig(task="PushCube-v1", num_demos=2, seed=5), out)
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    # the same config regenerates in place (worker count is not part of what the demos are),
    # also over a manifest written before a config field existed
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["config"]["action_noise"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    generate_demos(DemoConfig(task="PushCube-v1", num_demos=3, seed=0, workers=2), out)
    assert len(load_demos(out).trajectories) == 3


def test_interrupted_generation_leaves_nothing_complete(tmp_path):
    out = tmp_path / "demos"

    def interrupt(ok, attempts):
        if ok == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_demos(DemoConfig(task="PushCube-v1", num_demos=3), out, on_progress=interrupt)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DemoFileError, match="not found"):
        load_demos(out)


def test_corrupt_and_truncated_files_are_rejected(tmp_path, pushcube_demos):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(pushcube_demos, bad)
    h5 = bad / "trajectory.h5"
    h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])
    with pytest.raises(DemoFileError, match="checksum"):
        load_demos(bad)
    with pytest.raises(DemoFileError, match="corrupt or truncated"):
        load_demos(h5)
    (bad / "manifest.json").unlink()
    with pytest.raises(DemoFileError, match="no manifest"):
        load_demos(bad)


def test_loads_a_maniskill_trajectory_file(tmp_path):
    """A file in ManiSkill's own layout (no manifest, no stats) loads and gets fitted stats."""
    path = tmp_path / "trajectory.h5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for i, n in enumerate((6, 9)):
            g = f.create_group(f"traj_{i}")
            g["obs"] = rng.normal(size=(n + 1, 5)).astype(np.float32)
            g["actions"] = rng.uniform(-1, 1, size=(n, 7)).astype(np.float32)
    demos = load_demos(path)
    assert len(demos.trajectories) == 2 and demos.stats.obs_dim == 5


def test_bad_demo_config():
    with pytest.raises(ValueError, match="unknown task id"):
        DemoConfig(task="Nope-v1")
    with pytest.raises(ValueError, match="num_demos"):
        DemoConfig(num_demos=0)
    with pytest.raises(ValueError, match="no scripted corrector for PushCube-v1"):
        DemoConfig(task="PushCube-v1", source="corrector")
    with pytest.raises(ValueError, match="starts in hand"):
        DemoConfig(task="PlugCharger-v1", control_mode="pd_ee_delta_pose+fixed_gripper", source="planner")


def test_in_hand_plugcharger_demos_come_from_the_corrector_and_replay(tmp_path):
    """PlugCharger-v1's 6-D fixed-gripper mode starts with the charger in hand, where the motion
    planner does not apply: its demos come from the scripted corrector, in 6-D actions, and
    replay open-loop to success from their seeds."""
    from structrl.envs import ChunkedEnv, EnvSpec

    mode = "pd_ee_delta_pose+fixed_gripper"
    out = generate_demos(DemoConfig(task="PlugCharger-v1", control_mode=mode, num_demos=2), tmp_path / "pc")
    meta = json.loads((out / "trajectory.json").read_text())
    assert meta["source_type"] == "scripted_corrector"
    demos = load_demos(out)
    assert demos.control_mode == mode and len(demos.trajectories) == 2
    with ChunkedEnv(EnvSpec(task="PlugCharger-v1", control_mode=mode)) as env:
        for ep, tr in zip(meta["episodes"], demos.trajectories, strict=True):
            assert tr.actions.shape[1] == 6 and tr.success[-1] and not tr.success[:-1].any()
            obs = env.reset(ep["reset_kwargs"]["seed"])
            np.testing.assert_allclose(obs["state"][0], tr.obs[0], atol=1e-5)
            assert env.step_chunk(tr.actions).success_once[0]


def test_ignore_terminations_runs_past_success(pushcube_demos):
    """With ignore_terminations the demo's success does not end the episode (dense-reward RL)."""
    import json

    from structrl.envs import ChunkedEnv, EnvSpec

    meta = json.loads((pushcube_demos / "trajectory.json").read_text())
    tr = load_demos(pushcube_demos).trajectories[0]
    seed = meta["episodes"][0]["reset_kwargs"]["seed"]
    with (
        ChunkedEnv(EnvSpec(task="PushCube-v1")) as ends,
        ChunkedEnv(EnvSpec(task="PushCube-v1", ignore_terminations=True)) as runs_on,
    ):
        ends.reset(seed)
        runs_on.reset(seed)
        a, b = ends.step_chunk(tr.actions), runs_on.step_chunk(tr.actions)
    assert a.terminated[0] and a.success_once[0]
    assert not b.done[0] and b.success_once[0] and b.steps[0] == len(tr.actions)


def test_default_demo_dirs_name_the_corrector():
    from services.cli import default_demo_dir

    assert str(default_demo_dir("PickCube-v1", "pd_ee_delta_pose", 10, 0)) == (
        "data/demos/PickCube-v1/pd_ee_delta_pose-n10-seed0"
    )
    assert str(default_demo_dir("PickCube-v1", "pd_ee_delta_pose", 10, 0, "corrector")) == (
        "data/demos/PickCube-v1/pd_ee_delta_pose-corrector-n10-seed0"
    )


def test_dart_corrector_demos_record_clean_actions_along_noisy_executions(tmp_path):
    """With action_noise the env runs the corrector's action plus noise and the demo stores the
    corrector's own action: the recorded states come from the noisy run, so replaying the stored
    actions from the seed leaves them, while noise-free corrector demos replay exactly."""
    from structrl.envs import ChunkedEnv, EnvSpec

    def make(noise, name):
        cfg = DemoConfig(task="PickCube-v1", num_demos=2, source="corrector", action_noise=noise)
        return load_demos(generate_demos(cfg, tmp_path / name))

    clean, noisy, again = make(0.0, "clean"), make(0.05, "noisy"), make(0.05, "again")
    for a, b in zip(noisy.trajectories, again.trajectories, strict=True):  # reproducible by seed
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
    with ChunkedEnv(EnvSpec(task="PickCube-v1")) as env:

        def replay(tr, seed):
            obs = [env.reset(seed)["state"][0]]
            for act in tr.actions:
                obs.append(env.step(act[None])[0]["state"][0])
            return np.stack(obs)

        seeds = [
            ep["reset_kwargs"]["seed"]
            for ep in json.loads((tmp_path / "noisy" / "trajectory.json").read_text())["episodes"]
        ]
        for tr_clean, tr_noisy, seed in zip(clean.trajectories, noisy.trajectories, seeds, strict=True):
            assert tr_noisy.success[-1]
            np.testing.assert_allclose(replay(tr_clean, seed), tr_clean.obs, atol=1e-5)
            assert not np.allclose(replay(tr_noisy, seed)[1:], tr_noisy.obs[1:], atol=1e-4)
            assert set(np.unique(tr_noisy.actions[:, 6])) <= {-1.0, 1.0}  # the gripper is never noised
    with pytest.raises(ValueError, match="source='corrector'"):
        DemoConfig(task="PickCube-v1", source="planner", action_noise=0.1)
    with pytest.raises(ValueError, match="action_noise must be >= 0"):
        DemoConfig(task="PickCube-v1", source="corrector", action_noise=-1.0)
