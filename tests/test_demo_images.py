"""Demonstrations that record camera images (`DemoConfig.cameras`): the h5 layout, lossless
compression, the instruction in the metadata, and frames equal to what `ChunkedEnv` observes."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from structrl.data.dataset import load_demos
from structrl.data.demos import IMAGES_GROUP, DemoConfig, generate_demos
from structrl.envs import TASK_INSTRUCTIONS, ChunkedEnv, EnvSpec


@pytest.fixture(scope="module")
def image_demos(tmp_path_factory):
    cfg = DemoConfig(task="PushCube-v1", num_demos=2, seed=0, cameras=("base",), image_size=32)
    return generate_demos(cfg, tmp_path_factory.mktemp("demos") / "push-rgb")


def test_demos_record_each_camera_compressed_beside_the_state(image_demos):
    meta = json.loads((image_demos / "trajectory.json").read_text())
    info = meta["env_info"]
    assert info["env_kwargs"]["obs_mode"] == "rgb"
    assert info["cameras"] == ["base"] and info["image_size"] == 32
    assert info["instruction"] == TASK_INSTRUCTIONS["PushCube-v1"]
    with ChunkedEnv(EnvSpec(task="PushCube-v1", obs_mode="rgb", image_size=32)) as env:
        first = env.reset(meta["episodes"][0]["episode_seed"])
    with h5py.File(image_demos / "trajectory.h5", "r") as f:
        g = f["traj_0"]
        frames = g[f"{IMAGES_GROUP}/base"]
        steps = len(g["actions"])
        assert frames.shape == (steps + 1, 32, 32, 3) and frames.dtype == np.uint8
        assert frames.compression == "gzip" and frames.chunks == (1, 32, 32, 3)
        assert frames.id.get_storage_size() < frames.size  # compressed on disk
        # the policy's observation: the rgb mode's state and its first camera frame
        assert g["obs"].shape == (steps + 1, first["state"].shape[1])
        np.testing.assert_allclose(g["obs"][0], first["state"][0], atol=1e-5)
        np.testing.assert_array_equal(frames[0], first["images"]["base"][0])
        assert not np.array_equal(frames[0], frames[-1])  # the scene moves
    demos = load_demos(image_demos)  # the state loader reads the directory as before
    assert len(demos.trajectories) == 2


def test_bad_camera_configs_are_refused():
    with pytest.raises(ValueError, match="cameras must be distinct names"):
        DemoConfig(cameras=("wrist",))
    with pytest.raises(ValueError, match="image_size must be >= 1"):
        DemoConfig(cameras=("base",), image_size=0)


def test_corrector_demos_record_the_base_and_hand_cameras(tmp_path):
    from structrl.envs.experts import PickCubeCorrector

    cfg = DemoConfig(task="PickCube-v1", control_mode=PickCubeCorrector.control_mode, source="corrector",
                     num_demos=1, seed=0, cameras=("base", "hand"), image_size=32)  # fmt: skip
    out = generate_demos(cfg, tmp_path / "pick-rgb")
    with h5py.File(out / "trajectory.h5", "r") as f:
        g = f["traj_0"]
        base, hand = g[f"{IMAGES_GROUP}/base"][:], g[f"{IMAGES_GROUP}/hand"][:]
        steps = len(g["actions"])
    assert base.shape == hand.shape == (steps + 1, 32, 32, 3)
    assert not np.array_equal(base, hand)
    assert json.loads((out / "trajectory.json").read_text())["env_info"]["cameras"] == ["base", "hand"]


def test_planner_demos_with_the_hand_camera_plan_on_the_wrist_camera_panda_and_run_as_long():
    """With "hand" the planner, the replay source and the recorded env are one robot, the
    wrist-camera Panda (its camera link weighs 0.564 kg at the hand). A path planned on the bare
    Panda and replayed on it lagged, and the conversion to end-effector actions repeated steps to
    catch up: those demos ran ~50 % longer than the bare Panda's (85-105 steps against 55-74)."""
    from structrl.data.demos import _Worker
    from structrl.envs.wristcam import WRIST_CAMERA_UID

    with_hand = _Worker(DemoConfig(task="PushCube-v1", num_demos=1, cameras=("base", "hand"), image_size=16))
    bare = _Worker(DemoConfig(task="PushCube-v1", num_demos=1, cameras=("base",), image_size=16))
    envs = (with_hand.plan_env, with_hand.source_env, with_hand.target_env)
    assert [e.unwrapped.agent.uid for e in envs] == [WRIST_CAMERA_UID] * 3
    assert bare.plan_env.unwrapped.agent.uid == "panda"
    lengths = {}
    for name, worker in (("hand", with_hand), ("bare", bare)):
        ep = worker(0)
        assert ep is not None, name
        lengths[name] = len(ep.actions)
    assert abs(lengths["hand"] - lengths["bare"]) <= 0.1 * lengths["bare"], lengths
