"""Scripted correctors: what a SpaceMouse operator does, from the simulator's privileged state.

`PickCubeCorrector` steers the tool centre point above the cube, descends, closes the gripper
and carries the cube to the goal, in `pd_ee_delta_pose` actions (position deltas in the robot
base frame, which PickCube-v1 aligns with the world axes; 1.0 = the controller's 0.1 m limit).
It is a proportional controller on the pose error, not a motion plan: an operator corrects
the robot from where it is, which a precomputed plan from the initial state cannot do.

`PlugChargerCorrector` does the same for PlugCharger-v1 with the charger in hand (6-D,
`pd_ee_delta_pose+fixed_gripper`), and `PlugChargerGrasp` is the scripted grasp that puts it
there at reset (see `ChunkedEnv.reset`).

Rotation actions of `pd_ee_delta_pose` (mani-skill 3.0.1, `PDEEPoseController` with frame
"root_translation:root_aligned_body_rotation" and no target pose): the controller sets
`R_target = E(-0.1 * a_rot) @ R_tcp`, `p_target = p_tcp + 0.1 * a_pos`, where `a_rot` is first
clipped to norm 1 and E maps intrinsic XYZ Euler angles to a matrix. So a rotation delta turns
the tool about its own centre, about axes of the robot base frame (applied on the left), and
its sign is inverted: the controller scales by `rot_lower = -0.1` (ManiSkill issue #1469).
`ROT_ACTION_SCALE` carries that sign; a ManiSkill release that fixes it flips it to +0.1, which
the corrector tests catch (the servo then diverges).
"""

from __future__ import annotations

import numpy as np

ROT_ACTION_SCALE = -0.1  # radians (XYZ Euler, base frame) per unit of rotation action; sign: see above


def _p(x) -> np.ndarray:
    x = x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)
    return x.reshape(-1, 3)[0].astype(np.float64)


# -- rotation math on [N, ...] numpy arrays (quaternions w, x, y, z as SAPIEN stores them) ----
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """[N, 4] unit quaternions (w, x, y, z) -> [N, 3, 3] rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """[N, 3, 3] -> [N, 3] axis-angle (angle in [0, pi]); stable near 0, adequate short of pi."""
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.sin(angle)
    # angle / (2 sin angle) -> 1/2 as angle -> 0
    scale = np.where(sin > 1e-8, angle / (2 * np.maximum(sin, 1e-8)), 0.5)
    return skew * scale[..., None]


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """[N, 3] axis-angle -> [N, 3, 3] (Rodrigues)."""
    angle = np.linalg.norm(v, axis=-1)
    axis = v / np.maximum(angle, 1e-12)[..., None]
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = axis[..., 2], -axis[..., 1], axis[..., 0]
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def matrix_to_euler_xyz(r: np.ndarray) -> np.ndarray:
    """[N, 3, 3] -> [N, 3] intrinsic XYZ Euler angles (a, b, c) with R = Rx(a) Ry(b) Rz(c)."""
    a = np.arctan2(-r[..., 1, 2], r[..., 2, 2])
    b = np.arcsin(np.clip(r[..., 0, 2], -1.0, 1.0))
    c = np.arctan2(-r[..., 0, 1], r[..., 0, 0])
    return np.stack([a, b, c], -1)


def pose_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    """A ManiSkill `Pose` (batched) -> positions [N, 3] and rotation matrices [N, 3, 3]."""
    raw = pose.raw_pose
    raw = (raw.cpu().numpy() if hasattr(raw, "cpu") else np.asarray(raw)).reshape(-1, 7).astype(np.float64)
    return raw[:, :3], quat_to_matrix(raw[:, 3:])


def servo_action(p, r, p_target, r_target, *, pos_gain: float, max_rot_step: float) -> np.ndarray:
    """The [N, 6] pd_ee_delta_pose action that moves a tool at (p [N,3], r [N,3,3]) towards a target.

    Position: `pos_gain` action per metre of error, scaled down as a whole (keeping its
    direction, so the tool moves straight) when an axis would pass the limit. Rotation: a step
    of at most `max_rot_step` rad along the geodesic to `r_target`, expressed the way the
    controller applies it (left-multiplied in the base frame, Euler XYZ, `ROT_ACTION_SCALE`).
    """
    pos = pos_gain * (p_target - p)
    pos = pos / np.maximum(1.0, np.abs(pos).max(axis=-1, keepdims=True))
    err = matrix_to_rotvec(r_target @ np.swapaxes(r, -1, -2))  # world-frame error, left of r
    angle = np.linalg.norm(err, axis=-1, keepdims=True)
    step = err * np.minimum(1.0, max_rot_step / np.maximum(angle, 1e-12))
    rot = matrix_to_euler_xyz(rotvec_to_matrix(step)) / ROT_ACTION_SCALE
    return np.concatenate([pos, rot], -1)


def _to_base(sim, p: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses -> the robot base frame, the frame the controller acts in."""
    bp, br = pose_arrays(sim.agent.robot.pose)
    brt = np.swapaxes(br, -1, -2)
    return np.einsum("nij,nj->ni", brt, p - bp), brt @ r


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class PickCubeCorrector:
    """One action [7] per call for PickCube-v1 (pd_ee_delta_pose)."""

    task = "PickCube-v1"
    control_mode = "pd_ee_delta_pose"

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


class PlugChargerGrasp:
    """Scripted grasp of PlugCharger-v1's charger from the table: [N, 7] pd_ee_delta_pose actions.

    It grasps the charger *base* the way ManiSkill's motion-planned solution does: from above,
    closing across the base's short (y) side at its centre, with the hand tilted 15 degrees about
    the closing axis so that it leans back, away from the pegs (and later from the receptacle's
    face). Phases per sub-env: open and move 5 cm above the grasp along the tilted approach axis,
    descend, close, lift by `lift`. The grasp pose follows the charger until the gripper closes.
    Stateful (one instance per reset); `done` marks the sub-envs that finished the lift.
    """

    APPROACH, DESCEND, CLOSE, LIFT, DONE = range(5)

    def __init__(
        self,
        num_envs: int,
        *,
        tilt: float = np.deg2rad(15.0),
        approach: float = 0.05,
        lift: float = 0.06,
        close_steps: int = 6,
        pos_gain: float = 10.0,
        tol: float = 0.003,
        rot_tol: float = 0.03,
    ) -> None:
        self.tilt, self.approach, self.lift, self.close_steps = tilt, approach, lift, close_steps
        self.pos_gain, self.tol, self.rot_tol = pos_gain, tol, rot_tol
        self.phase = np.full(num_envs, self.APPROACH)
        self._closed_for = np.zeros(num_envs, np.int64)
        self._hold_p = np.zeros((num_envs, 3))
        self._hold_r = np.tile(np.eye(3), (num_envs, 1, 1))

    @property
    def done(self) -> np.ndarray:
        return self.phase == self.DONE

    def holds(self, sim, *, min_height: float = 0.04, tol: float = 0.003, rot_tol: float = 0.1) -> np.ndarray:
        """[N] bool: finished, grasping the charger, lifted above `min_height`, and holding it the
        intended way (the tool within `tol` m and `rot_tol` rad of the planned grasp of the base)."""
        grasping = sim.agent.is_grasping(sim.charger)
        grasping = (grasping.cpu().numpy() if hasattr(grasping, "cpu") else np.asarray(grasping)).reshape(-1)
        base_p, base_r = pose_arrays(sim.charger_base_pose)
        tcp_p, tcp_r = pose_arrays(sim.agent.tcp.pose)
        # planned: the tool at the base centre, axes (charger x, -y, -z) tilted about the closing axis
        pos_err = np.linalg.norm(tcp_p - base_p, axis=-1)
        planned_r = np.diag([1.0, -1.0, -1.0]) @ _rot_y(self.tilt)
        rot_err = np.linalg.norm(matrix_to_rotvec(planned_r.T @ np.swapaxes(base_r, -1, -2) @ tcp_r), axis=-1)
        lifted = base_p[:, 2] > min_height
        return self.done & grasping.astype(bool) & lifted & (pos_err < tol) & (rot_err < rot_tol)

    def grasp_pose(self, sim) -> tuple[np.ndarray, np.ndarray]:
        """The tool pose that grasps the charger base as it lies now (world frame)."""
        base_p, base_r = pose_arrays(sim.charger_base_pose)
        cx = base_r[:, :, 0] * np.array([1.0, 1.0, 0.0])  # the charger lies flat: its x axis, levelled
        cx /= np.linalg.norm(cx, axis=-1, keepdims=True)
        down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), cx.shape)
        closing = np.cross(down, cx)  # = -(charger y): then (closing x approaching) = charger x
        r = np.stack([cx, closing, down], -1) @ _rot_y(self.tilt)  # tool axes: ortho, closing, approaching
        return base_p, r

    def __call__(self, sim) -> np.ndarray:
        n = len(self.phase)
        tcp_p, tcp_r = pose_arrays(sim.agent.tcp.pose)
        grasp_p, grasp_r = self.grasp_pose(sim)
        target_p, target_r = grasp_p.copy(), grasp_r.copy()
        grip = np.ones(n)
        for i in range(n):
            ph = self.phase[i]
            if ph == self.APPROACH:
                target_p[i] = grasp_p[i] - self.approach * grasp_r[i][:, 2]
            elif ph in (self.CLOSE, self.LIFT, self.DONE):
                target_p[i], target_r[i] = self._hold_p[i], self._hold_r[i]
                grip[i] = -1.0
        pos_err = np.linalg.norm(target_p - tcp_p, axis=-1)
        rot_err = np.linalg.norm(matrix_to_rotvec(target_r @ np.swapaxes(tcp_r, -1, -2)), axis=-1)
        reached = (pos_err < self.tol) & (rot_err < self.rot_tol)
        for i in range(n):  # advance the phases on this step's state
            ph = self.phase[i]
            if ph == self.APPROACH and reached[i]:
                self.phase[i] = self.DESCEND
            elif ph == self.DESCEND and reached[i]:
                self.phase[i] = self.CLOSE
                self._hold_p[i], self._hold_r[i] = grasp_p[i], grasp_r[i]
            elif ph == self.CLOSE:
                self._closed_for[i] += 1
                if self._closed_for[i] >= self.close_steps:
                    self.phase[i] = self.LIFT
                    self._hold_p[i] = self._hold_p[i] + np.array([0.0, 0.0, self.lift])
            elif ph == self.LIFT and pos_err[i] < 2 * self.tol:
                self.phase[i] = self.DONE
        p_b, r_b = _to_base(sim, tcp_p, tcp_r)
        tp_b, tr_b = _to_base(sim, target_p, target_r)
        arm = servo_action(p_b, r_b, tp_b, tr_b, pos_gain=self.pos_gain, max_rot_step=0.1)
        return np.concatenate([arm, grip[:, None]], -1).astype(np.float32)


class PlugChargerCorrector:
    """One action [6] per call for PlugCharger-v1 with the charger in hand (pd_ee_delta_pose+fixed_gripper).

    It servos the *charger* to the receptacle through the tool, keeping whatever grasp it finds:
    each call, the tool target is the charger target composed with the charger-to-tool transform
    measured now, so a charger that slipped in the hand is still aimed right. The charger target,
    in the goal frame (x = insertion axis, pegs forward; 0 = inserted), from the current state:
    - on the axis (lateral offset and angle within the coarse tolerances) and no further back than
      the pre-insertion pose: `insert_step` further along x, up to a gate `gate` before the goal
      (peg tips just short of the face) until aligned within the fine tolerances (the slots have
      0.5 mm of clearance), then up to the goal. Pegs already in that drift past the engaged
      tolerances are backed out to the gate;
    - off the axis but in front of the pre-insertion plane (beside the receptacle): straight back
      along x to that plane, keeping its lateral offset, so it never sweeps across the receptacle;
    - otherwise the pre-insertion pose, `standoff` before the goal on its axis.
    The lateral target is the axis and the orientation the goal's throughout. A proportional
    controller, not a plan (see the module docstring for the rotation convention).
    """

    task = "PlugCharger-v1"
    control_mode = "pd_ee_delta_pose+fixed_gripper"  # it never opens the hand: the in-hand start
    PEG_LENGTH = 0.016  # PlugCharger-v1's pegs: the tips reach the face at x = -PEG_LENGTH

    def __init__(
        self,
        *,
        standoff: float = 0.05,
        gate: float = 0.02,
        insert_step: float = 0.01,
        pos_gain: float = 10.0,
        max_rot_step: float = 0.1,
        coarse_tol: tuple[float, float] = (0.003, 0.05),
        fine_tol: tuple[float, float] = (0.0005, 0.02),
        engaged_tol: tuple[float, float] = (0.002, 0.1),
        axial_tol: float = 0.003,
    ) -> None:
        self.standoff = standoff  # m before the goal on its axis: the pre-insertion pose
        self.gate = gate  # m before the goal: wait here for the fine alignment
        self.insert_step = insert_step  # m ahead of the charger on the axis while inserting
        self.pos_gain = pos_gain  # action per metre of tool position error (0.1 m -> 1.0)
        self.max_rot_step = max_rot_step  # rad per step, the controller's limit
        # (lateral offset m, angle rad) tolerances
        self.coarse_tol, self.fine_tol, self.engaged_tol = coarse_tol, fine_tol, engaged_tol
        self.axial_tol = axial_tol

    def charger_target(self, rel_p: np.ndarray, angle: float) -> np.ndarray:
        """The charger's target position in the goal frame, from its position there and its angle."""
        x, y, z = (float(v) for v in rel_p)
        lateral = float(np.hypot(y, z))

        def within(tol: tuple[float, float]) -> bool:
            return lateral < tol[0] and angle < tol[1]

        if x > -self.PEG_LENGTH and not within(self.engaged_tol):
            return np.array([-self.gate, y, z])  # jammed or drifting: back out along the axis
        if within(self.coarse_tol) and x > -self.standoff - self.axial_tol:
            limit = 0.0 if within(self.fine_tol) or x > -self.PEG_LENGTH else -self.gate
            return np.array([min(limit, max(x, -self.standoff) + self.insert_step), 0.0, 0.0])
        if x > -self.standoff + self.axial_tol:
            return np.array([-self.standoff, y, z])
        return np.array([-self.standoff, 0.0, 0.0])

    def __call__(self, sim) -> np.ndarray:
        goal_p, goal_r = (a[:1] for a in pose_arrays(sim.goal_pose))
        ch_p, ch_r = (a[:1] for a in pose_arrays(sim.charger.pose))
        tcp_p, tcp_r = (a[:1] for a in pose_arrays(sim.agent.tcp.pose))
        goal_rt = np.swapaxes(goal_r, -1, -2)
        rel_p = np.einsum("nij,nj->ni", goal_rt, ch_p - goal_p)[0]
        angle = float(np.linalg.norm(matrix_to_rotvec(goal_rt @ ch_r)[0]))
        target_rel = self.charger_target(rel_p, angle)
        target_ch_p = goal_p + np.einsum("nij,j->ni", goal_r, target_rel)
        # the tool target keeps the current grasp: T_tool* = T_charger* (T_charger^-1 T_tool)
        ch_rt = np.swapaxes(ch_r, -1, -2)
        in_hand_p, in_hand_r = np.einsum("nij,nj->ni", ch_rt, tcp_p - ch_p), ch_rt @ tcp_r
        target_p = target_ch_p + np.einsum("nij,nj->ni", goal_r, in_hand_p)
        target_r = goal_r @ in_hand_r
        p_b, r_b = _to_base(sim, tcp_p, tcp_r)
        tp_b, tr_b = _to_base(sim, target_p, target_r)
        action = servo_action(p_b, r_b, tp_b, tr_b, pos_gain=self.pos_gain, max_rot_step=self.max_rot_step)
        return action[0].astype(np.float32)


CORRECTORS = {PickCubeCorrector.task: PickCubeCorrector, PlugChargerCorrector.task: PlugChargerCorrector}


def corrector_episode(
    env, corrector, seed: int, max_steps: int, *, action_noise: float = 0.0, rng: np.random.Generator | None = None
) -> dict[str, np.ndarray]:
    """One episode of `corrector` alone on a ChunkedEnv from `seed`, until success, termination,
    truncation or `max_steps`: obs [L+1, S], actions [L, D], rewards [L], success [L], and in
    rgb mode images {camera: uint8 [L+1, H, W, 3]}.

    With `action_noise` > 0 the env executes the corrector's action plus N(0, action_noise^2) on
    the pos and rot dims (clipped to [-1, 1]); `actions` holds the corrector's noise-free ones.
    """
    if action_noise > 0 and rng is None:
        raise ValueError("action_noise needs an rng")
    noisy = np.asarray(env.groups.pos + env.groups.rot, np.int64)
    first = env.reset(seed)
    obs = [first["state"][0]]
    frames = {c: [x[0]] for c, x in first.get("images", {}).items()}
    actions, rewards, success = [], [], []
    for _ in range(max_steps):
        action = np.asarray(corrector(env.sim), np.float32)
        executed = action.copy()
        if action_noise > 0:
            executed[noisy] = np.clip(executed[noisy] + rng.normal(0.0, action_noise, len(noisy)), -1.0, 1.0)
        o, r, term, trunc, succ = env.step(executed[None])
        obs.append(o["state"][0])
        for c, x in o.get("images", {}).items():
            frames[c].append(x[0])
        actions.append(action)
        rewards.append(float(r[0]))
        success.append(bool(succ[0]))
        if succ[0] or term[0] or trunc[0]:
            break
    out = {"obs": np.stack(obs), "actions": np.stack(actions), "rewards": np.asarray(rewards, np.float32),
           "success": np.asarray(success, bool)}  # fmt: skip
    if frames:
        out["images"] = {c: np.stack(x) for c, x in frames.items()}
    return out
