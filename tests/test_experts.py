"""The scripted corrector robot-sim's operator uses: it must solve the task it corrects."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mani_skill.utils.geometry import rotation_conversions as rc

from structrl.envs.experts import (
    PickCubeCorrector,
    PlugChargerCorrector,
    corrector_episode,
    matrix_to_euler_xyz,
    matrix_to_rotvec,
    pose_arrays,
    quat_to_matrix,
    rotvec_to_matrix,
    servo_action,
)
from structrl.envs.maniskill import ChunkedEnv, EnvSpec

FIXED = "pd_ee_delta_pose+fixed_gripper"


def _wins(env, corrector, seeds, steps) -> list[bool]:
    """Per seed: the episode ended in success with the sparse reward 1 on its last step."""
    out = []
    for seed in seeds:
        ep = corrector_episode(env, corrector, seed, steps)
        out.append(bool(ep["success"][-1]) and float(ep["rewards"][-1]) == 1.0)
    return out


def test_the_pickcube_corrector_solves_pickcube_from_reset():
    with ChunkedEnv(EnvSpec(task="PickCube-v1", max_episode_steps=100, reward_mode="sparse")) as env:
        wins = _wins(env, PickCubeCorrector(), range(5), 100)
    assert sum(wins) == 5, wins


def test_rotation_helpers_match_maniskills_conversions():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = quat_to_matrix(q)
    np.testing.assert_allclose(r, rc.quaternion_to_matrix(torch.from_numpy(q)).numpy(), atol=1e-10)
    # the controller maps its rotation action through euler_angles_to_matrix(., "XYZ")
    np.testing.assert_allclose(rc.euler_angles_to_matrix(torch.from_numpy(matrix_to_euler_xyz(r)), "XYZ"), r, atol=1e-9)
    v = rng.normal(size=(64, 3)) * rng.uniform(0, 1, size=(64, 1))  # angles < ~2.7 rad
    np.testing.assert_allclose(rotvec_to_matrix(v), rc.axis_angle_to_matrix(torch.from_numpy(v)).numpy(), atol=1e-10)
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(v)), v, atol=1e-8)
    np.testing.assert_allclose(matrix_to_rotvec(np.eye(3)[None]), 0.0)


@pytest.fixture(scope="module")
def plug_env():
    spec = EnvSpec(task="PlugCharger-v1", control_mode=FIXED, max_episode_steps=100, reward_mode="sparse")
    with ChunkedEnv(spec) as env:
        yield env


def _angle_to(sim, r_target) -> float:
    _, r = pose_arrays(sim.agent.tcp.pose)
    return float(np.linalg.norm(matrix_to_rotvec(r_target @ np.swapaxes(r, -1, -2))))


def test_servo_action_follows_the_controllers_rotation_convention(plug_env):
    """Rotation deltas turn the tool about base-frame axes with ManiSkill's inverted sign."""
    sim = plug_env.sim
    plug_env.reset(0)
    _, r0 = pose_arrays(sim.agent.tcp.pose)
    for axis in np.eye(3) * 0.15:
        target = rotvec_to_matrix(axis[None]) @ r0  # turned about a world (= base) axis
        plug_env.reset(0)
        for _ in range(6):
            p, r = pose_arrays(sim.agent.tcp.pose)
            plug_env.step(servo_action(p, r, p, target, pos_gain=10.0, max_rot_step=0.1))
        assert _angle_to(sim, target) < 0.03, axis


@pytest.mark.parametrize("seed", [0, 1, 194])  # 194: the hand would hit the receptacle; picked up further back
def test_the_fixed_gripper_plugcharger_reset_starts_with_the_charger_in_hand(plug_env, seed):
    sim = plug_env.sim
    obs = plug_env.reset(seed)
    assert bool(sim.agent.is_grasping(sim.charger)[0])
    assert float(sim.charger.pose.p[0, 2]) > 0.05  # lifted off the table (rests at 0.012)
    assert int(sim.elapsed_steps[0]) == 0  # the pre-grasp steps are not the caller's
    start = pose_arrays(sim.charger.pose)[0]
    for _ in range(5):
        plug_env.step(np.zeros((1, 6)))
    assert bool(sim.agent.is_grasping(sim.charger)[0])  # the restored grasp holds
    assert np.linalg.norm(pose_arrays(sim.charger.pose)[0] - start) < 0.003
    np.testing.assert_array_equal(plug_env.reset(seed)["state"], obs["state"])  # deterministic


def test_the_plugcharger_corrector_solves_plugcharger_from_the_in_hand_start(plug_env):
    wins = _wins(plug_env, PlugChargerCorrector(), range(5), 100)
    assert sum(wins) == 5, wins


def test_the_7d_plugcharger_reset_is_unchanged():
    with ChunkedEnv(EnvSpec(task="PlugCharger-v1", reward_mode="sparse")) as env:
        env.reset(0)
        assert float(env.sim.charger.pose.p[0, 2]) == pytest.approx(0.012, abs=1e-3)  # on the table
        assert not bool(env.sim.agent.is_grasping(env.sim.charger)[0])
