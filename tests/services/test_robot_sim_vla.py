"""`structrl robot-sim` against a served tiny pi0 on real parts (a real uvicorn and Redis, a real
rendered ManiSkill env): the robot renders the cameras `GET /v1/policy` names at its image size,
acts with them and the task's prompt, and posts its chunks with the frames of both observations."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
from test_inference_vla import CAMERAS, PROMPT, SIDE, C, S, served
from vla_checkpoints import tiny_vla_checkpoint

from services.robot_sim import RobotSimConfig, run_robot_sim
from services.store import ReplayBuffer
from structrl.frozen_base import FROZEN_BASE
from structrl.transitions import image_field, unpack_prompts

STEPS = 3 * C  # three chunks


def test_robot_sim_drives_a_vla_with_its_cameras_and_prompt(tmp_path, redis_url, redis_client):
    ckpt = str(tiny_vla_checkpoint(tmp_path / "pi0", state_dim=S, cameras=CAMERAS))
    out = tmp_path / "sim.json"
    with served(redis_url, ckpt, replay="sim") as url:
        result = run_robot_sim(RobotSimConfig(url=url, episodes=1, control_hz=0, intervention_rate=0,
                                              max_episode_steps=STEPS, out=str(out)))  # fmt: skip
    assert result["episodes"] == 1 and result["chunks"] == 3 and result["acknowledged"] == 3
    assert json.loads(out.read_text())["chunks"] == 3
    rows = ReplayBuffer(redis_client, "sim-online", capacity=100).rows([0, 1, 2])
    assert unpack_prompts(rows["prompt"], rows["prompt_len"]) == [PROMPT] * 3
    for camera in CAMERAS:
        frames, after = rows[image_field(camera)], rows[image_field(camera, next_obs=True)]
        assert frames.shape == (3, SIDE, SIDE, 3) and frames.dtype == np.uint8
        assert frames.std() > 0  # rendered, not blank
        # a chunk's next observation is the next chunk's observation, frames included
        np.testing.assert_array_equal(after[:-1], frames[1:])
    # the two cameras are two sensors
    assert not np.array_equal(rows[image_field("base")], rows[image_field("hand")])


@pytest.mark.parametrize(
    ("cameras", "camera_map", "message"),
    [
        (["rgb"], (), "the small decoder reading the rgb image"),
        (["base_0_rgb"], (), r"cameras \['base_0_rgb'\], which are no sensor camera"),
        (["base"], ("wrist=hand",), r"--camera-map names \['wrist'\], which the served policy does not read"),
    ],
)
def test_robot_sim_names_a_camera_it_cannot_render(cameras, camera_map, message):
    with pytest.raises(ValueError, match=message):
        RobotSimConfig(camera_map=camera_map).sensors(cameras)


def test_camera_map_renders_a_sensor_for_a_policy_camera():
    cfg = RobotSimConfig(camera_map=("base_0_rgb=base",))
    assert cfg.sensors(["base_0_rgb", "hand"]) == {"base_0_rgb": "base", "hand": "hand"}
    assert RobotSimConfig().sensors([]) == {}  # a state policy


@pytest.mark.parametrize("pair", ["base", "=base", "base_0_rgb="])
def test_a_malformed_camera_map_is_one_line(pair):
    with pytest.raises(ValueError, match="is not POLICY_CAMERA=SENSOR"):
        RobotSimConfig(camera_map=(pair,))


@pytest.mark.slow
def test_the_stack_adapts_a_vla_from_robot_sim(tmp_path):
    """`structrl stack up` with a tiny pi0 (no Prometheus): robot-sim acts through the server with
    rendered frames; the AWAC learner trains on them and publishes versions that leave out the
    frozen VLM; the server, started from the checkpoint, takes them; stack down leaves nothing."""
    from services.awac_run import AWACOptions
    from services.stack import StackUpConfig, _alive, down, status, up
    from services.store import WeightStore, connect

    ckpt = str(tiny_vla_checkpoint(tmp_path / "pi0", state_dim=S, cameras=CAMERAS))
    d = tmp_path / "stack"
    learner = AWACOptions(min_transitions=4, batch_size=4, critic_warmup=2, publish_every=2, utd=4.0)
    state = up(StackUpConfig(checkpoint=ckpt, run="vla", dir=str(d), learner=learner, prometheus=False))
    try:
        url = state["inference_url"]
        assert httpx.get(f"{url}/v1/policy").json()["cameras"] == list(CAMERAS)
        result = run_robot_sim(RobotSimConfig(url=url, episodes=2, control_hz=0, intervention_rate=0,
                                              max_episode_steps=STEPS, run_name="sim"))  # fmt: skip
        assert result["acknowledged"] == 6
        weights = WeightStore(connect(state["redis_url"]), "vla")
        deadline = time.monotonic() + 120
        while httpx.get(f"{url}/v1/policy").json()["version"] < 2:
            assert time.monotonic() < deadline, (d / "logs" / "learner.log").read_text()[-2000:]
            time.sleep(0.25)
        _, tensors, config = weights.load()
        assert FROZEN_BASE in config and not any(k.startswith("model.paligemma.") for k in tensors)
    finally:
        pids = dict(status(str(d)).get("pids", {}))
        down(str(d))
    assert pids and not any(_alive(p) for p in pids.values())
