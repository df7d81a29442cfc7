"""Scripted correctors: what a SpaceMouse operator does, from the simulator's privileged state.

`PickCubeCorrector` steers the tool centre point above the cube, descends, closes the gripper
and carries the cube to the goal, in `pd_ee_delta_pose` actions (position deltas in the robot
base frame, which PickCube-v1 aligns with the world axes; 1.0 = the controller's 0.1 m limit).
It is a proportional controller on the pose error, not a motion plan: an operator corrects
the robot from where it is, which a precomputed plan from the initial state cannot do.
"""

from __future__ import annotations

import numpy as np


def _p(x) -> np.ndarray:
    x = x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)
    return x.reshape(-1, 3)[0].astype(np.float64)


class PickCubeCorrector:
    """One action [7] per call for PickCube-v1 (pd_ee_delta_pose)."""

    task = "PickCube-v1"

    def __init__(self, *, gain: float = 10.0, hover: float = 0.04, tol: float = 0.006) -> None:
        self.gain = gain  # action per metre of error (0.1 m error -> full-scale 1.0)
        self.hover = hover
        self.tol = tol

    def __call__(self, sim) -> np.ndarray:
        tcp, cube, goal = _p(sim.agent.tcp.pose.p), _p(sim.cube.pose.p), _p(sim.goal_site.pose.p)
        grasped = bool(np.asarray(sim.agent.is_grasping(sim.cube)).reshape(-1)[0])
        action = np.zeros(7, np.float32)
        if grasped:
            target, grip = goal, -1.0
        else:
            above = cube + np.array([0.0, 0.0, self.hover])
            aligned = np.linalg.norm((tcp - cube)[:2]) < self.tol
            if not aligned and tcp[2] < above[2] - self.tol:
                target = np.array([tcp[0], tcp[1], above[2]])  # lift clear before moving sideways
            elif not aligned:
                target = above
            else:
                target = cube
            close = aligned and abs(tcp[2] - cube[2]) < self.tol
            grip = -1.0 if close else 1.0
        action[:3] = np.clip(self.gain * (target - tcp), -1.0, 1.0)
        action[6] = grip
        return action


CORRECTORS = {PickCubeCorrector.task: PickCubeCorrector}
