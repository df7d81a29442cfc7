"""The wrist-camera Panda with a renderable camera housing.

ManiSkill 3.0.1's `panda_wristcam` (panda_v3.urdf) draws the RealSense D415 on its wrist with
`d415.stl`, a 21 MB mesh of 425,160 triangles. Every camera that sees the robot rasterises all of
them, and on lavapipe (the CPU Vulkan driver) that is most of an RGB observation: 64x64 captures
of PushCube-v1 took ~100 ms (base camera) and ~60 ms (hand camera) against ~25 and ~40 ms with the
housing's convex hull (12,608 triangles, the same extents), and the two renders differed in one
base-camera pixel (by 17 of 255) and no hand-camera pixel.

`use_light_wrist_camera()` registers, under ManiSkill's own uid "panda_wristcam" (so the tasks'
robot-specific set-up, keyframes and the motion planner's SRDF still apply), a subclass whose URDF
is a copy of panda_v3.urdf that differs in one visual mesh: the housing's convex hull. Links,
joints, inertias and every collision shape are ManiSkill's, so physics is unchanged; the other
meshes keep their relative names, through links to ManiSkill's asset folders, so that ManiSkill's
motion planner (mplib) loads the copy as it loads the original. The copy and the hull are written
once into the user's cache directory (`STRUCTRL_CACHE`, else `$XDG_CACHE_HOME/structrl`, else
`~/.cache/structrl`), keyed by a layout version, the mani-skill version and the source files'
contents; concurrent processes write to temporary names and rename into place.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

WRIST_CAMERA_UID = "panda_wristcam"
HOUSING_MESH = "realsense2_description/meshes/d415.stl"
_registered = False
_LAYOUT = b"2: relative mesh names through links"  # part of the cache key: a new layout, a new copy


def cache_dir() -> Path:
    """Where StructRL keeps files it derives from installed packages."""
    if os.environ.get("STRUCTRL_CACHE"):
        return Path(os.environ["STRUCTRL_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "structrl"


def light_urdf(source_urdf: Path, out_dir: Path) -> Path:
    """A copy of the wrist-camera Panda's URDF in `out_dir` whose camera housing is its convex
    hull, every other mesh under its own relative name through links to ManiSkill's asset folders,
    and the SRDF beside it under the same stem (the motion planner finds it by name). Returns the URDF's path; an
    existing copy of the same sources is reused."""
    import mani_skill
    import trimesh

    assets = source_urdf.parent
    urdf_text = source_urdf.read_text()
    if f'filename="{HOUSING_MESH}"' not in urdf_text:
        raise RuntimeError(f"{source_urdf} no longer draws the camera housing with {HOUSING_MESH}")
    srdf = source_urdf.with_suffix(".srdf")
    digest = hashlib.blake2b(digest_size=8)
    digest.update(_LAYOUT)
    for f in (source_urdf, srdf, assets / HOUSING_MESH):
        digest.update(f.read_bytes())
    target = out_dir / f"panda_wristcam-mani_skill-{mani_skill.__version__}-{digest.hexdigest()}"
    urdf = target / source_urdf.name
    if urdf.is_file():
        return urdf
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".wristcam-", dir=out_dir))
    hull = trimesh.load(assets / HOUSING_MESH, force="mesh").convex_hull
    hull.export(staging / "d415_hull.stl")

    # every other mesh keeps its relative name, reached through a link to its folder of ManiSkill's
    # assets: mplib (the motion planner) reads a mesh relative to the URDF's folder, and its
    # collision meshes' convex versions (<mesh>.convex.stl) are ManiSkill's files beside them
    names = re.findall(r'filename="([^"]*)"', urdf_text)
    for top in sorted({Path(n).parts[0] for n in names if n != HOUSING_MESH and not os.path.isabs(n)}):
        (staging / top).symlink_to(assets / top, target_is_directory=True)
    text = urdf_text.replace(f'filename="{HOUSING_MESH}"', 'filename="d415_hull.stl"')
    (staging / source_urdf.name).write_text(text)
    (staging / srdf.name).write_bytes(srdf.read_bytes())
    try:
        os.rename(staging, target)  # atomic; another process may have got there first
    except OSError:
        if not urdf.is_file():
            raise
        for f in staging.iterdir():
            f.unlink()
        staging.rmdir()
    return urdf


def use_light_wrist_camera() -> None:
    """Make ManiSkill's "panda_wristcam" the same robot with the convex-hull camera housing, in
    this process (idempotent). Call before creating an env with that robot."""
    global _registered
    if _registered:
        return
    from mani_skill.agents.registration import register_agent
    from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

    source = Path(PandaWristCam.urdf_path)
    path = str(light_urdf(source, cache_dir()))

    class LightHousingPandaWristCam(PandaWristCam):
        """ManiSkill's wrist-camera Panda, its D415 housing drawn as the mesh's convex hull."""

        uid = WRIST_CAMERA_UID
        urdf_path = path

    import logging

    from mani_skill.utils.logging_utils import logger

    level = logger.level  # register_agent warns that it overrides the uid: that is the point
    logger.setLevel(logging.ERROR)
    try:
        register_agent(override=True)(LightHousingPandaWristCam)
    finally:
        logger.setLevel(level)
    _registered = True
