"""The wrist-camera Panda with its camera housing as a convex hull: the same robot, the same
physics, the same pictures (but for a pixel or so where the base camera sees the housing)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh
from mani_skill.agents.registration import REGISTERED_AGENTS, register_agent
from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

from structrl.envs import ChunkedEnv, EnvSpec
from structrl.envs.wristcam import HOUSING_MESH, WRIST_CAMERA_UID, light_urdf, use_light_wrist_camera

SOURCE = Path(PandaWristCam.urdf_path)


def _mesh_of(element: ET.Element) -> str | None:
    mesh = element.find("geometry/mesh")
    return None if mesh is None else mesh.get("filename")


def _origin(element: ET.Element) -> dict | None:
    origin = element.find("origin")
    return None if origin is None else origin.attrib


def test_the_copy_differs_from_maniskills_urdf_in_the_housings_visual_mesh_only(tmp_path):
    path = light_urdf(SOURCE, tmp_path)
    src, new = ET.parse(SOURCE).getroot(), ET.parse(path).getroot()
    assert [j.attrib for j in src.iter("joint")] == [j.attrib for j in new.iter("joint")]
    assert [ET.tostring(j) for j in src.iter("joint")] == [ET.tostring(j) for j in new.iter("joint")]
    src_links, new_links = src.findall("link"), new.findall("link")
    assert [x.get("name") for x in src_links] == [x.get("name") for x in new_links]
    changed = []
    for a, b in zip(src_links, new_links, strict=True):
        assert [ET.tostring(x) for x in a.findall("inertial")] == [ET.tostring(x) for x in b.findall("inertial")]
        for kind in ("collision", "visual"):
            for ea, eb in zip(a.findall(kind), b.findall(kind), strict=True):
                ma, mb = _mesh_of(ea), _mesh_of(eb)
                if ma is None:  # a primitive shape: copied as it is
                    assert ET.tostring(ea) == ET.tostring(eb)
                elif ma == HOUSING_MESH:
                    changed.append((a.get("name"), kind))
                    assert mb == "d415_hull.stl" and (path.parent / mb).is_file()
                else:  # the same file, under its own name through a link to ManiSkill's assets
                    assert mb == ma and (path.parent / mb).resolve() == (SOURCE.parent / ma).resolve()
                assert _origin(ea) == _origin(eb)
    assert changed == [("camera_link", "visual")]
    assert (path.parent / SOURCE.with_suffix(".srdf").name).read_bytes() == SOURCE.with_suffix(".srdf").read_bytes()
    full = trimesh.load(SOURCE.parent / HOUSING_MESH, force="mesh")
    hull = trimesh.load(path.parent / "d415_hull.stl", force="mesh")
    np.testing.assert_allclose(hull.bounds, full.bounds, atol=1e-6)
    assert hull.is_watertight and len(hull.faces) < len(full.faces) / 20


def test_the_copy_is_written_once_and_reused(tmp_path):
    first = light_urdf(SOURCE, tmp_path)
    stamp = first.stat().st_mtime_ns
    assert light_urdf(SOURCE, tmp_path) == first and first.stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [first.parent.name]  # no staging left behind


def _episode(seed: int, actions: np.ndarray) -> dict:
    spec = EnvSpec(task="PushCube-v1", obs_mode="rgb", cameras=("base", "hand"), image_size=64)
    with ChunkedEnv(spec) as env:
        robot = type(env.sim.agent)
        out = [env.reset(seed)]
        out += [env.step(a[None])[0] for a in actions]
    return {"robot": robot, "state": np.stack([o["state"] for o in out]),
            **{c: np.stack([o["images"][c] for o in out]) for c in spec.cameras}}  # fmt: skip


@pytest.fixture
def stock_then_light():
    """Run ManiSkill's own wrist-camera Panda, then the light one, in this process."""
    use_light_wrist_camera()
    light = REGISTERED_AGENTS[WRIST_CAMERA_UID].agent_cls
    assert light is not PandaWristCam and light.urdf_path != PandaWristCam.urdf_path
    register_agent(override=True)(PandaWristCam)
    try:
        yield lambda: register_agent(override=True)(light)
    finally:
        register_agent(override=True)(light)


def test_the_light_robot_moves_and_renders_as_maniskills(stock_then_light):
    actions = np.random.default_rng(0).uniform(-1, 1, (4, 7)).astype(np.float32)
    stock = _episode(5, actions)
    stock_then_light()
    light = _episode(5, actions)
    assert stock["robot"] is PandaWristCam and light["robot"] is not PandaWristCam
    np.testing.assert_array_equal(light["state"], stock["state"])  # the physics is ManiSkill's
    np.testing.assert_array_equal(light["hand"], stock["hand"])  # the housing is out of its view
    differ = np.abs(light["base"].astype(int) - stock["base"].astype(int)).max(-1) > 0
    assert differ.mean() < 0.005, f"{differ.sum()} of {differ.size} base-camera pixels differ"
