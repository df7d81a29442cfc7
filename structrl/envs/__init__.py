"""ManiSkill environment layer: chunked stepping, action groups, explicit seeding."""

from structrl.envs.groups import CONTROL_MODE_GROUPS, GROUP_NAMES, ActionGroups, action_groups
from structrl.envs.instructions import TASK_INSTRUCTIONS, instruction
from structrl.envs.maniskill import CAMERA_SENSORS, TASK_HORIZONS, ChunkedEnv, ChunkResult, EnvSpec, episode_seeds

__all__ = [
    "CAMERA_SENSORS",
    "CONTROL_MODE_GROUPS",
    "GROUP_NAMES",
    "TASK_HORIZONS",
    "TASK_INSTRUCTIONS",
    "ActionGroups",
    "ChunkResult",
    "ChunkedEnv",
    "EnvSpec",
    "action_groups",
    "episode_seeds",
    "instruction",
]
