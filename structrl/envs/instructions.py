"""Task instructions: the language half of a VLA's observation.

ManiSkill tasks carry no instruction text, so the project defines one string per supported task
here, in one table. The strings say what success means for the task (ManiSkill's `evaluate`),
in plain words; the tiny VLA presets build their word vocabulary from them
(`structrl.models.vla.word_vocabulary(TASK_INSTRUCTIONS.values(), ...)`), so a changed string
changes those tokenizers: treat them as part of a checkpoint's interface.
"""

from __future__ import annotations

TASK_INSTRUCTIONS: dict[str, str] = {
    "PushCube-v1": "push the cube to the goal region",
    "PickCube-v1": "pick up the cube and move it to the goal position",
    "StackCube-v1": "stack the red cube on top of the green cube",
    "PegInsertionSide-v1": "insert the peg into the hole in the side of the box",
    "PlugCharger-v1": "plug the charger into the receptacle",
}


def instruction(task: str) -> str:
    """The instruction string of a supported task."""
    if task not in TASK_INSTRUCTIONS:
        raise ValueError(f"no instruction for task {task!r}; defined for: {sorted(TASK_INSTRUCTIONS)}")
    return TASK_INSTRUCTIONS[task]
