"""ManiSkill environment layer: chunked stepping, action groups, explicit seeding."""

from structrl.envs.groups import CONTROL_MODE_GROUPS, GROUP_NAMES, ActionGroups, action_groups
from structrl.envs.maniskill import TASK_HORIZONS, ChunkedEnv, ChunkResult, EnvSpec, episode_seeds

__all__ = [
    "CONTROL_MODE_GROUPS",
    "GROUP_NAMES",
    "TASK_HORIZONS",
    "ActionGroups",
    "ChunkResult",
    "ChunkedEnv",
    "EnvSpec",
    "action_groups",
    "episode_seeds",
]
