"""Action groups (position / rotation / gripper) declared per control mode.

Structured noise scales each group separately, so a control mode without a declared layout
cannot be used for RL: `action_groups` raises instead of guessing.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

GROUP_NAMES = ("pos", "rot", "grip")


@dataclass(frozen=True)
class ActionGroups:
    """Index lists into the action dimension for each group; a group may be empty."""

    pos: tuple[int, ...]
    rot: tuple[int, ...]
    grip: tuple[int, ...]

    def __post_init__(self) -> None:
        flat = [*self.pos, *self.rot, *self.grip]
        if sorted(flat) != list(range(len(flat))):
            raise ValueError(f"action groups must partition 0..D-1 exactly, got {self}")

    @property
    def action_dim(self) -> int:
        return len(self.pos) + len(self.rot) + len(self.grip)

    def indices(self, name: str) -> tuple[int, ...]:
        if name not in GROUP_NAMES:
            raise ValueError(f"unknown action group {name!r}; expected one of {GROUP_NAMES}")
        return getattr(self, name)

    def group_of(self) -> tuple[int, ...]:
        """For each action dimension d, the index (0 pos, 1 rot, 2 grip) of its group."""
        out = [0] * self.action_dim
        for g, name in enumerate(GROUP_NAMES):
            for d in self.indices(name):
                out[d] = g
        return tuple(out)

    def to_dict(self) -> dict[str, list[int]]:
        return {name: list(self.indices(name)) for name in GROUP_NAMES}

    @classmethod
    def from_dict(cls, d: dict[str, list[int]]) -> ActionGroups:
        unknown = set(d) - set(GROUP_NAMES)
        if unknown:
            raise ValueError(f"unknown action group(s) {sorted(unknown)}")
        return cls(**{name: tuple(int(i) for i in d.get(name, ())) for name in GROUP_NAMES})


# A control mode with this suffix holds the gripper fixed: the policy's action has no gripper
# dimension and the controller's is formed by appending a constant gripper command (see
# `FixedGripper` in maniskill.py).
FIXED_GRIPPER_SUFFIX = "+fixed_gripper"

# Panda arm with gripper: 3 translation, 3 rotation (axis-angle delta), 1 gripper.
_EE_DELTA_POSE = ActionGroups(pos=(0, 1, 2), rot=(3, 4, 5), grip=(6,))

CONTROL_MODE_GROUPS: Mapping[str, ActionGroups] = MappingProxyType({
    "pd_ee_delta_pose": _EE_DELTA_POSE,
    "pd_ee_target_delta_pose": _EE_DELTA_POSE,
    "pd_ee_pose": _EE_DELTA_POSE,
    # Position-only end-effector control: no rotation group.
    "pd_ee_delta_pos": ActionGroups(pos=(0, 1, 2), rot=(), grip=(3,)),
    # The 6-D pose mode with the gripper held fixed (the paper's plug-charger-in).
    "pd_ee_delta_pose" + FIXED_GRIPPER_SUFFIX: ActionGroups(pos=(0, 1, 2), rot=(3, 4, 5), grip=()),
})  # fmt: skip


def action_groups(control_mode: str) -> ActionGroups:
    """The declared groups of `control_mode`; a clear error when none are declared."""
    try:
        return CONTROL_MODE_GROUPS[control_mode]
    except KeyError:
        raise ValueError(
            f"control mode {control_mode!r} has no declared action groups; declared: {sorted(CONTROL_MODE_GROUPS)}"
        ) from None
