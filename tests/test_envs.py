"""The ManiSkill layer on real environments: chunked stepping, groups, seeding, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from structrl.envs import TASK_HORIZONS, ActionGroups, ChunkedEnv, EnvSpec, action_groups, episode_seeds


def test_default_groups():
    g = action_groups("pd_ee_delta_pose")
    assert (g.pos, g.rot, g.grip) == ((0, 1, 2), (3, 4, 5), (6,))
    assert g.group_of() == (0, 0, 0, 1, 1, 1, 2)
    fixed = action_groups("pd_ee_delta_pose+fixed_gripper")
    assert fixed.action_dim == 6 and fixed.grip == ()


def test_groups_must_partition():
    with pytest.raises(ValueError, match="partition"):
        ActionGroups(pos=(0, 1), rot=(1,), grip=())


def test_bad_specs_name_what_is_wrong():
    with pytest.raises(ValueError, match="unknown task id 'NoSuchTask-v0'"):
        EnvSpec(task="NoSuchTask-v0")
    with pytest.raises(ValueError, match="control mode 'pd_joint_vel' has no declared action groups"):
        EnvSpec(control_mode="pd_joint_vel")
    with pytest.raises(ValueError, match="obs_mode"):
        EnvSpec(obs_mode="pointcloud")


def _random_chunk(rng, c, d):
    return rng.uniform(-1, 1, size=(c, d)).astype(np.float32)


def test_chunk_reward_is_the_sum_of_step_rewards():
    spec = EnvSpec(task="PushCube-v1")
    rng = np.random.default_rng(0)
    chunks = [_random_chunk(rng, 5, 7) for _ in range(4)]
    with ChunkedEnv(spec) as a, ChunkedEnv(spec) as b:
        a.reset(7)
        b.reset(7)
        for chunk in chunks:
            res = a.step_chunk(chunk)
            per_step = [b.step(chunk[i][None])[1][0] for i in range(5)]
            assert res.steps[0] == 5
            np.testing.assert_allclose(res.rewards[0], per_step, rtol=1e-6)
            assert res.reward[0] == pytest.approx(sum(per_step), rel=1e-5)
            np.testing.assert_allclose(res.obs["state"], b._obs["state"], rtol=1e-6)


def test_chunk_stops_early_at_truncation():
    spec = EnvSpec(task="PushCube-v1", max_episode_steps=7)
    with ChunkedEnv(spec) as env:
        env.reset(0)
        first = env.step_chunk(np.zeros((5, 7)))
        second = env.step_chunk(np.zeros((5, 7)))
    assert first.steps[0] == 5 and not first.done[0]
    assert second.steps[0] == 2 and second.truncated[0]
    assert (second.rewards[0, 2:] == 0).all()


def test_chunk_shape_is_checked():
    with ChunkedEnv(EnvSpec(task="PushCube-v1")) as env:
        env.reset(0)
        with pytest.raises(ValueError, match=r"chunk must be \[1, C, 7\]"):
            env.step_chunk(np.zeros((5, 6)))


def test_actions_are_clipped_to_the_action_space():
    with ChunkedEnv(EnvSpec(task="PushCube-v1")) as a, ChunkedEnv(EnvSpec(task="PushCube-v1")) as b:
        a.reset(3)
        b.reset(3)
        ra = a.step_chunk(np.full((3, 7), 5.0))
        rb = b.step_chunk(np.full((3, 7), 1.0))
    np.testing.assert_allclose(ra.obs["state"], rb.obs["state"])


@pytest.mark.parametrize("task", sorted(TASK_HORIZONS))
def test_every_supported_task_steps(task):
    mode = "pd_ee_delta_pose+fixed_gripper" if task == "PlugCharger-v1" else "pd_ee_delta_pose"
    with ChunkedEnv(EnvSpec(task=task, control_mode=mode)) as env:
        obs = env.reset(0)
        res = env.step_chunk(np.zeros((5, env.action_dim)))
    assert obs["state"].ndim == 2 and np.isfinite(obs["state"]).all()
    assert res.steps[0] == 5 and np.isfinite(res.reward).all()
    assert env.action_dim == (6 if task == "PlugCharger-v1" else 7)


def _initial_states(worker_seed, episodes=3):
    with ChunkedEnv(EnvSpec(task="PickCube-v1")) as env:
        return [env.reset(episode_seeds(worker_seed, e))["state"].copy() for e in range(episodes)]


def test_workers_differ_and_reruns_repeat():
    w0, w1, w0_again = _initial_states(0), _initial_states(1), _initial_states(0)
    for a, b in zip(w0, w0_again, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(w0, w1, strict=True):
        assert not np.allclose(a, b)
    # episodes within a worker differ too
    assert not np.allclose(w0[0], w0[1])


def test_episode_seeds_are_distinct():
    seeds = {s for w in range(8) for e in range(50) for s in episode_seeds(w, e)}
    assert len(seeds) == 400


def test_rgb_observations():
    with ChunkedEnv(EnvSpec(task="PushCube-v1", obs_mode="rgb", image_size=32)) as env:
        obs = env.reset(0)
        res = env.step_chunk(np.zeros((2, 7)))
    assert obs["rgb"].shape == (1, 32, 32, 3) and obs["rgb"].dtype == np.uint8
    assert obs["rgb"].max() > 0  # a real rendered image through lavapipe
    assert res.obs["state"].shape[0] == 1
