"""ManiSkill adapter: make an env by task id, execute action chunks, seed reproducibly.

One `ChunkedEnv` owns `num_envs` ManiSkill sub-environments (1 on the CPU backend, which
supports one env per process; many on the GPU backend). Every array crossing this boundary is
numpy with a leading env axis: observations [N, obs_dim], chunks [N, C, D].

RGB observations (`obs_mode="rgb"`): every requested sensor camera (`EnvSpec.cameras`: "base",
ManiSkill's `base_camera`, which every supported task has; "hand", the Panda's wrist camera,
which ManiSkill mounts only on its `panda_wristcam` robot, so asking for it selects that robot)
rendered at `image_size` x `image_size` through the render backend (Mesa lavapipe on a machine
without a GPU), plus the proprioceptive and task state. The observation is
{"state": [N, S] float32, "images": {camera: [N, H, W, 3] uint8}, "rgb": the first camera's
images (what the small decoder reads), "prompt": [N] str (the task's instruction,
`structrl.envs.instructions`)}. Images are not resized here: the model family's one
preprocessing function (`structrl.models.vla.preprocess_images`) takes them to its size.

Seeding: every `reset` takes an explicit seed per sub-env. ManiSkill auto-resets without a seed
draw from the process-wide torch RNG, so forked workers would replay the same initial states;
we never rely on auto-reset and always pass seeds derived from (worker seed, episode index).

Chunks render once: `step_chunk` steps the physics, reward and termination for every action of
a chunk but computes the observation (for RGB: renders every camera, ~50-200 ms a step on
lavapipe against ~5 ms of physics) only where one is returned: after the chunk's last executed
action, and on the GPU backend also where a sub-env stops inside the chunk. `_advance` is
ManiSkill 3.0.1's `BaseEnv.step` and its time-limit wrapper without the observation (the supported
tasks' rewards read only `info`); tests/test_env_observe.py holds it to the gym env's own `step`.

In-hand starts: PlugCharger-v1 lays the charger on the table, which a policy whose gripper is
held closed (`pd_ee_delta_pose+fixed_gripper`) could never pick up. The paper's
plug-charger-in starts with the charger in the hand, so in that mode `reset` grasps it first
with a scripted controller (`PlugChargerGrasp`) and then re-anchors the episode at the grasped
state: the caller's episode starts there, with step 0, and no pre-grasp step counts toward its
time limit, its rewards or its success.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from structrl.envs.experts import PlugChargerGrasp
from structrl.envs.groups import FIXED_GRIPPER_SUFFIX, ActionGroups, action_groups
from structrl.envs.instructions import instruction
from structrl.envs.wristcam import WRIST_CAMERA_UID, use_light_wrist_camera

# Tasks that need no downloaded assets and that we support and test, with the horizon used for
# training and evaluation (motion-planned demos run 70-150 steps, longer than ManiSkill's
# defaults, so the defaults would cut demonstrations short).
TASK_HORIZONS: dict[str, int] = {
    "PushCube-v1": 100,
    "PickCube-v1": 150,
    "StackCube-v1": 250,
    "PegInsertionSide-v1": 300,
    "PlugCharger-v1": 300,
}
DEFAULT_CONTROL_MODE = "pd_ee_delta_pose"
# PlugCharger's motion-planned solution keeps the gripper closed on the charger throughout.
FIXED_GRIPPER_COMMAND = -1.0
# Tasks whose fixed-gripper mode starts with the object in hand, grasped at reset by a script.
IN_HAND_START_TASKS = frozenset({"PlugCharger-v1"})
# Bound on each attempt of the scripted pre-grasp (it takes 36 steps on average, 50 at most
# over 400 seeds).
PRE_GRASP_MAX_STEPS = 80
# Our camera names -> ManiSkill's sensor names; "hand" exists on the wrist-camera Panda only.
CAMERA_SENSORS: dict[str, str] = {"base": "base_camera", "hand": "hand_camera"}
WRIST_CAMERA_ROBOT = WRIST_CAMERA_UID
# How far (m) the charger is moved back towards the robot on each attempt, see `_start_in_hand`.
PRE_GRASP_RETREATS = (0.0, 0.08)


@dataclass(frozen=True)
class EnvSpec:
    """What identifies an environment; validated before any simulator is created."""

    task: str = "PushCube-v1"
    control_mode: str = DEFAULT_CONTROL_MODE
    obs_mode: str = "state"  # "state" or "rgb" (RGB camera + proprioceptive state)
    num_envs: int = 1
    backend: str = "auto"  # "auto" (GPU simulation when CUDA is present), "cpu" or "gpu"
    max_episode_steps: int | None = None  # None: the task's horizon from TASK_HORIZONS
    image_size: int = 64
    cameras: tuple[str, ...] = ("base",)  # rgb mode: the sensor cameras rendered (CAMERA_SENSORS)
    reward_mode: str | None = None  # None: the task's default; else "sparse", "dense", "normalized_dense", "none"
    # Run every episode to the horizon instead of ending it at success. With a dense reward this
    # is what RL needs: ending at success would forfeit the (maximal) reward of the remaining
    # steps, teaching the policy to avoid succeeding.
    ignore_terminations: bool = False

    def __post_init__(self) -> None:
        if self.task not in TASK_HORIZONS:
            raise ValueError(f"unknown task id {self.task!r}; supported: {sorted(TASK_HORIZONS)}")
        action_groups(self.control_mode)  # raises for a mode without declared groups
        if self.obs_mode not in ("state", "rgb"):
            raise ValueError(f"obs_mode must be 'state' or 'rgb', got {self.obs_mode!r}")
        if self.backend not in ("auto", "cpu", "gpu"):
            raise ValueError(f"backend must be 'auto', 'cpu' or 'gpu', got {self.backend!r}")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if self.reward_mode not in (None, "sparse", "dense", "normalized_dense", "none"):
            raise ValueError(f"unknown reward_mode {self.reward_mode!r}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        unknown = [c for c in self.cameras if c not in CAMERA_SENSORS]
        if unknown or not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names from {sorted(CAMERA_SENSORS)}, got {list(self.cameras)}")
        if self.image_size < 1:
            raise ValueError(f"image_size must be >= 1, got {self.image_size}")

    @property
    def instruction(self) -> str:
        """The task's instruction string (`structrl.envs.instructions.TASK_INSTRUCTIONS`)."""
        return instruction(self.task)

    @property
    def horizon(self) -> int:
        return self.max_episode_steps or TASK_HORIZONS[self.task]

    @property
    def groups(self) -> ActionGroups:
        return action_groups(self.control_mode)

    @property
    def base_control_mode(self) -> str:
        return self.control_mode.removesuffix(FIXED_GRIPPER_SUFFIX)

    def resolved_backend(self) -> str:
        if self.backend != "auto":
            return self.backend
        import torch

        return "gpu" if torch.cuda.is_available() else "cpu"


@dataclass
class ChunkResult:
    """Outcome of executing one chunk in each sub-env ([N] arrays unless noted)."""

    obs: dict  # observation after the last executed step (`ChunkedEnv` docs: its keys)
    reward: np.ndarray  # summed over executed steps
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray  # success flag at the last executed step
    success_once: np.ndarray  # success at any executed step of this chunk
    steps: np.ndarray  # number of steps executed (< C after an early stop)
    rewards: np.ndarray = field(repr=False)  # [N, C] per-step rewards, 0 after a stop

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated


def make_gym_env(spec: EnvSpec, *, render: bool = False, max_episode_steps: int | None = None):
    """The raw ManiSkill gym env for `spec` (base control mode), and the backend it runs on.

    Demonstration recording uses this too, so recorded observations match `ChunkedEnv`'s.
    """
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    backend = spec.resolved_backend()
    if backend == "cpu" and spec.num_envs != 1:
        raise ValueError("ManiSkill's CPU backend runs one env per process; use num_envs=1 or backend='gpu'")
    kwargs = dict(
        obs_mode="state" if spec.obs_mode == "state" else "rgb",
        control_mode=spec.base_control_mode,
        num_envs=spec.num_envs,
        sim_backend="physx_cpu" if backend == "cpu" else "physx_cuda",
        max_episode_steps=max_episode_steps or spec.horizon,
        render_mode="rgb_array" if render else None,
    )
    if spec.reward_mode is not None:
        kwargs["reward_mode"] = spec.reward_mode
    if spec.obs_mode == "state" and not render:
        kwargs["render_backend"] = "none"
    if spec.obs_mode == "rgb":
        kwargs["sensor_configs"] = dict(width=spec.image_size, height=spec.image_size)
        if "hand" in spec.cameras:
            use_light_wrist_camera()  # the same robot, its camera housing cheap to render
            kwargs["robot_uids"] = WRIST_CAMERA_ROBOT
    env = gym.make(spec.task, **kwargs)
    if spec.obs_mode == "rgb":
        from mani_skill.utils.wrappers.flatten import FlattenRGBDObservationWrapper

        env = FlattenRGBDObservationWrapper(env, rgb=True, depth=False, state=True)
    return env, backend


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _time_limit(env) -> int | None:
    """The episode length at which the gym env's time-limit wrapper truncates, if it has one."""
    while env is not None:
        limit = getattr(env, "_max_episode_steps", None)
        if limit is not None:
            return int(limit)
        env = getattr(env, "env", None)
    return None


def sensor_order(env) -> list[str]:
    """The ManiSkill sensor names of a (wrapped) env in the order its flattened RGB stacks them."""
    return list(env.unwrapped.scene.sensors)


def split_cameras(rgb: np.ndarray, sensors: list[str], cameras: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The flattening wrapper's RGB [..., H, W, 3 x sensors] -> {camera: uint8 [..., H, W, 3]}."""
    out = {}
    for camera in cameras:
        k = sensors.index(CAMERA_SENSORS[camera])
        out[camera] = np.ascontiguousarray(rgb[..., 3 * k : 3 * k + 3]).astype(np.uint8, copy=False)
    return out


def _copy_obs(obs: dict) -> dict:
    return {k: _copy_obs(v) if isinstance(v, dict) else v.copy() for k, v in obs.items()}


def _assign_rows(dst: dict, src: dict, rows: np.ndarray) -> None:
    """dst[k][rows] = src[k][rows] for every array of an observation (nested: images)."""
    for k, v in src.items():
        if isinstance(v, dict):
            _assign_rows(dst[k], v, rows)
        else:
            dst[k][rows] = v[rows]


def _at_rest(state: dict) -> dict:
    """A ManiSkill state dict with every velocity zeroed. Rows: actors [p 3, q 4, v 3, w 3],
    articulations [root p 3, root q 4, root v 3, root w 3, qpos dof, qvel dof]."""
    out = {group: {name: x.clone() for name, x in entries.items()} for group, entries in state.items()}
    for x in out.get("actors", {}).values():
        x[:, 7:] = 0
    for x in out.get("articulations", {}).values():
        dof = (x.shape[1] - 13) // 2
        x[:, 7:13] = 0
        x[:, 13 + dof :] = 0
    return out


class ChunkedEnv:
    """A ManiSkill env stepped one C x D action chunk at a time."""

    def __init__(self, spec: EnvSpec, *, render: bool = False) -> None:
        self.spec = spec
        env, backend = make_gym_env(spec, render=render)
        self._env = env
        self.backend = backend
        self.groups = spec.groups
        self.action_dim = self.groups.action_dim
        self._fixed_gripper = spec.control_mode.endswith(FIXED_GRIPPER_SUFFIX)
        low, high = env.action_space.low, env.action_space.high
        low, high = np.asarray(low).reshape(-1, low.shape[-1])[0], np.asarray(high).reshape(-1, high.shape[-1])[0]
        if self._fixed_gripper:
            low, high = low[:-1], high[:-1]
        if low.shape[0] != self.action_dim:
            raise ValueError(
                f"control mode {spec.control_mode!r} declares {self.action_dim} action dims but "
                f"{spec.task} exposes {low.shape[0]}"
            )
        self.action_low = low.astype(np.float32)
        self.action_high = high.astype(np.float32)
        self.in_hand_start = self._fixed_gripper and spec.task in IN_HAND_START_TASKS
        self._obs: dict | None = None
        self._max_episode_steps = _time_limit(env)
        # the flattening wrapper stacks the sensors' RGB along channels, in the scene's sensor order
        self._sensor_order = sensor_order(env) if spec.obs_mode == "rgb" else []
        missing = [c for c in spec.cameras if spec.obs_mode == "rgb" and CAMERA_SENSORS[c] not in self._sensor_order]
        if missing:
            raise ValueError(f"{spec.task} has no camera(s) {missing}; its sensors: {self._sensor_order}")

    # -- observations --------------------------------------------------------------------
    @property
    def sim(self):
        """The underlying ManiSkill env, for privileged state (scripted correctors); never a policy's input."""
        return self._env.unwrapped

    def _convert_obs(self, obs) -> dict:
        n = self.spec.num_envs
        if isinstance(obs, dict):
            out = {"state": _np(obs["state"]).reshape(n, -1).astype(np.float32)}
            rgb = _np(obs["rgb"])
            images = split_cameras(rgb.reshape(n, *rgb.shape[-3:]), self._sensor_order, self.spec.cameras)
            out["images"] = images
            out["rgb"] = images[self.spec.cameras[0]]
            out["prompt"] = np.full(n, self.spec.instruction)
            return out
        return {"state": _np(obs).reshape(n, -1).astype(np.float32)}

    @property
    def obs_dim(self) -> int:
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs["state"].shape[-1]

    # -- control -------------------------------------------------------------------------
    def reset(self, seeds: list[int] | int) -> dict:
        """Reset every sub-env with an explicit seed (one int per sub-env, or one for N=1)."""
        seeds = [seeds] if isinstance(seeds, int) else list(seeds)
        if len(seeds) != self.spec.num_envs:
            raise ValueError(f"need {self.spec.num_envs} seeds, got {len(seeds)}")
        seed = seeds if len(seeds) > 1 else seeds[0]
        obs, _ = self._env.reset(seed=seed)
        if self.in_hand_start:
            obs = self._start_in_hand(seeds)
        self._obs = self._convert_obs(obs)
        return self._obs

    def _start_in_hand(self, seeds: list[int]):
        """Grasp PlugCharger's charger with the 7-D controller, then restart the episode there.

        The script steps the physics only (no step count, observation or reward); a second
        reset with `reset_to_env_states` then restores the grasped state, at rest, with the
        step counter at 0, and returns its observation through every wrapper. That reset skips
        the task's episode initialisation, so the goal drawn by the first reset (same seed)
        stays.

        Where the hand would hit the receptacle (about 1 seed in 100: the charger lies close
        to it, turned by more than ~45 degrees), the grasp fails; those sub-envs are reset
        again with the charger moved `PRE_GRASP_RETREATS` m back towards the robot, which only
        changes where on the table it is picked up. Deterministic given the seeds; raises,
        naming them, when no attempt grasps.
        """
        sim, n = self.sim, self.spec.num_envs
        seed = seeds if len(seeds) > 1 else seeds[0]
        retreat = np.zeros(n)
        held = np.zeros(n, bool)
        for attempt, shift in enumerate(PRE_GRASP_RETREATS):
            if attempt > 0:
                retreat = np.where(held, retreat, shift)
                # Rebuilt (CPU: one env, ~0.1 s): PhysX keeps contact caches across teleports,
                # and the charger never left the table, so the failed attempt (its touches of
                # the receptacle) would carry into this one and make it depend on history.
                self._env.reset(seed=seed, options={"reconfigure": self.backend == "cpu"})
                charger = sim.charger.get_state().clone()  # [N, 13]: position, quaternion, velocities
                charger[:, 0] -= charger.new_tensor(retreat)  # x: towards the robot's base
                sim.set_state_dict({"actors": {"charger": charger}})
            script = PlugChargerGrasp(n)
            for _ in range(PRE_GRASP_MAX_STEPS):
                if script.done.all():
                    break
                action = script(sim)
                # Physics only: BaseEnv.step would also count the step and render every camera
                # (seconds per reset in RGB mode). mani-skill is pinned (3.0.1), so the private
                # method's behaviour is fixed; the re-anchoring reset below observes once.
                sim._step_action(action[0] if self.backend == "cpu" else action)  # noqa: SLF001
            held = script.holds(sim)
            if held.all():
                break
        else:
            failed = [s for s, ok in zip(seeds, held, strict=True) if not ok]
            raise RuntimeError(
                f"{self.spec.task}: the scripted pre-grasp of the charger failed for seed(s) {failed} "
                f"(charger moved back by {list(PRE_GRASP_RETREATS)} m, {PRE_GRASP_MAX_STEPS} steps each); "
                f"the episode would start without it in hand"
            )
        # at rest, like any ManiSkill start (the lift's residual velocities and grasp jitter go)
        state = _at_rest(sim.get_state_dict())
        obs, _ = self._env.reset(seed=seed, options={"reset_to_env_states": {"env_states": state}})
        return obs

    def _controller_action(self, action: np.ndarray) -> np.ndarray:
        action = np.clip(action, self.action_low, self.action_high).astype(np.float32)
        if self._fixed_gripper:
            grip = np.full((*action.shape[:-1], 1), FIXED_GRIPPER_COMMAND, np.float32)
            action = np.concatenate([action, grip], axis=-1)
        return action

    def _advance(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """One control step of every sub-env with a [N, D] action, without an observation:
        (reward, terminated, truncated, success) as [N] arrays and ManiSkill's info, the values
        the gym env's `step` returns. That step is `BaseEnv.step` (mani-skill is pinned at 3.0.1):
        the action, the step count, `get_info`, `get_reward`, termination on success or fail, and
        the time-limit wrapper's truncation at `elapsed_steps >= max_episode_steps`; only its
        `get_obs` is left to `_observe`. The reward is computed without the observation, which
        none of the supported tasks' reward functions reads."""
        sim, n = self.sim, self.spec.num_envs
        act = self._controller_action(np.asarray(action, np.float32).reshape(n, -1))
        applied = sim._step_action(act[0] if self.backend == "cpu" else act)  # noqa: SLF001
        sim._elapsed_steps += 1  # noqa: SLF001
        info = sim.get_info()
        reward = sim.get_reward(obs=None, action=applied, info=info)
        stop = np.zeros(n, bool)
        for key in ("success", "fail"):
            if key in info:
                stop |= _np(info[key]).reshape(n).astype(bool)
        success = _np(info["success"]).reshape(n).astype(bool) if "success" in info else np.zeros(n, bool)
        if self._max_episode_steps is None:
            truncated = np.zeros(n, bool)
        else:
            truncated = (_np(sim.elapsed_steps) >= self._max_episode_steps).reshape(-1)
            truncated = np.broadcast_to(truncated, (n,)).copy()
        terminated = np.zeros(n, bool) if self.spec.ignore_terminations else stop
        return _np(reward).reshape(n).astype(np.float32), terminated, truncated, success, info

    def _observe(self, info: dict) -> dict:
        """The observation of the current state, as the gym env's `step` would return it (the
        sensors rendered for RGB); it becomes `self._obs`."""
        raw = self.sim.get_obs(info)
        self.sim._last_obs = raw  # noqa: SLF001  (as BaseEnv.step keeps it, for a reset to env states given observations)
        self._obs = self._convert_obs(self._env.observation(raw) if self.spec.obs_mode == "rgb" else raw)
        return self._obs

    def step(self, action: np.ndarray):
        """One env step with a [N, D] action (clipped to the action space)."""
        reward, terminated, truncated, success, info = self._advance(action)
        return self._observe(info), reward, terminated, truncated, success

    def step_chunk(self, chunk: np.ndarray) -> ChunkResult:
        """Execute a [N, C, D] (or [C, D] for N=1) chunk; stop early on termination or truncation.

        A sub-env that stops mid-chunk executes no further actions of that chunk; on the GPU
        backend the others go on, and the stopped one's rewards are masked until reset.
        """
        n = self.spec.num_envs
        chunk = np.asarray(chunk, np.float32)
        if chunk.ndim == 2:
            chunk = chunk[None]
        if chunk.shape[0] != n or chunk.shape[2] != self.action_dim:
            raise ValueError(f"chunk must be [{n}, C, {self.action_dim}], got {list(chunk.shape)}")
        c = chunk.shape[1]
        rewards = np.zeros((n, c), np.float32)
        active = np.ones(n, bool)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        success = np.zeros(n, bool)
        success_once = np.zeros(n, bool)
        steps = np.zeros(n, np.int64)
        last_obs = _copy_obs(self._obs) if n > 1 else None
        obs = self._obs
        for i in range(c):
            r, term, trunc, succ, info = self._advance(chunk[:, i])
            rewards[active, i] = r[active]
            steps[active] += 1
            success[active] = succ[active]
            success_once |= succ & active
            terminated |= term & active
            truncated |= trunc & active
            stopped = active & (term | trunc)
            last = i == c - 1 or not (active & ~stopped).any()
            # a sub-env's observation is needed where it stops and after the chunk's last action;
            # the rows still running are overwritten by a later observation
            if last or stopped.any():
                obs = self._observe(info)
                if last_obs is not None:
                    _assign_rows(last_obs, obs, active)
            active &= ~stopped
            if not active.any():
                break
        return ChunkResult(
            obs=last_obs if last_obs is not None else obs,
            reward=rewards.sum(1),
            terminated=terminated,
            truncated=truncated,
            success=success,
            success_once=success_once,
            steps=steps,
            rewards=rewards,
        )

    def reset_envs(self, env_idx: list[int], seeds: list[int]) -> dict:
        """Reset only the sub-envs `env_idx`, each with its own seed; returns every sub-env's
        observation (the others' are unchanged). The CPU backend's single env resets whole.

        On the GPU backend each sub-env is reset alone: ManiSkill seeds a partial reset's
        initial state from the first seed it is given, so a batch of seeds would not give each
        sub-env the state its own seed gives.
        """
        if len(env_idx) != len(seeds):
            raise ValueError(f"need one seed per reset sub-env, got {len(env_idx)} envs and {len(seeds)} seeds")
        if any(not 0 <= i < self.spec.num_envs for i in env_idx):
            raise ValueError(f"sub-env indices must be in [0, {self.spec.num_envs}), got {env_idx}")
        if self.spec.num_envs == 1:
            return self.reset(list(seeds))
        if self.in_hand_start:
            raise NotImplementedError("partial resets of in-hand PlugCharger starts are not supported")
        import torch

        obs = None
        for i, seed in zip(env_idx, seeds, strict=True):
            idx = torch.tensor([i], device=self.sim.device)
            obs, _ = self._env.reset(seed=int(seed), options={"env_idx": idx})
        if obs is not None:
            self._obs = self._convert_obs(obs)
        return self._obs

    def render(self) -> np.ndarray:
        """An RGB frame [H, W, 3] of sub-env 0 (needs render=True at construction)."""
        frame = _np(self._env.render())
        return frame.reshape(-1, *frame.shape[-3:])[0].astype(np.uint8)

    def close(self) -> None:
        self._env.close()

    def __enter__(self) -> ChunkedEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def episode_seeds(worker_seed: int, episode: int, num_envs: int = 1) -> list[int]:
    """Seeds for episode `episode` of a worker: distinct across workers, episodes and sub-envs.

    Uses numpy's SeedSequence so nearby worker seeds give unrelated streams.
    """
    ss = np.random.SeedSequence([worker_seed, episode])
    return [int(s) for s in ss.generate_state(num_envs, dtype=np.uint32) % (2**31 - 1)]
