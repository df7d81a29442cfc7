"""Demonstrations from ManiSkill's motion-planning solutions, converted to the training mode.

For each seed: the official solution plans in `pd_joint_pos`; the joint-position actions are
then re-executed through ManiSkill's controller conversion into the target control mode
(`pd_ee_delta_pose` by default) on a second env whose every step we record. A demo is kept
when the converted execution succeeds; it ends at the first successful step.

Output is one directory, written atomically, in ManiSkill's trajectory layout:
  trajectory.h5     traj_<i>/{obs [L+1,S], actions [L,D], rewards, terminated, truncated, success}
                    and, with `cameras`, traj_<i>/obs_images/<camera> uint8 [L+1, H, W, 3]
  trajectory.json   env_info + per-episode metadata (seed, control mode, length); with
                    `cameras`, env_info also has "cameras", "image_size" and the task's
                    "instruction" (`structrl.envs.instructions`)
  stats.json        observation / action normalisation statistics
  manifest.json     what was generated, how fast, and the sha256 of every file

Images (`DemoConfig.cameras`, for policies that read them): the sensor cameras of `ChunkedEnv`'s
rgb mode, rendered at `image_size` on every recorded step, and `obs` is then the rgb mode's
state vector (proprioception and task state, without the object poses of the state mode), the
observation such a policy acts on. Each camera is one HDF5 dataset chunked per frame and
compressed losslessly (gzip level `IMAGE_GZIP_LEVEL`, with the byte-shuffle filter): any HDF5
reader decodes it with no codec of ours, frame by frame.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from structrl.data.dataset import IMAGES_GROUP
from structrl.data.io import atomic_dir, sha256_file
from structrl.data.normalize import NormStats
from structrl.envs.groups import FIXED_GRIPPER_SUFFIX
from structrl.envs.instructions import instruction
from structrl.envs.maniskill import (
    FIXED_GRIPPER_COMMAND,
    IN_HAND_START_TASKS,
    WRIST_CAMERA_ROBOT,
    EnvSpec,
    make_gym_env,
    sensor_order,
    split_cameras,
)
from structrl.envs.wristcam import use_light_wrist_camera

# Conversion may take a few extra steps per planned step; this cap only bounds a runaway.
_RECORD_STEP_CAP = 2000
DEMO_FILES = ("trajectory.h5", "trajectory.json", "stats.json")
IMAGE_GZIP_LEVEL = 4


@dataclass(frozen=True)
class DemoConfig:
    task: str = "PushCube-v1"
    num_demos: int = 10
    seed: int = 0
    control_mode: str = "pd_ee_delta_pose"
    workers: int = 1
    max_attempts: int | None = None  # None: 5 x num_demos seeds before giving up
    # "planner": ManiSkill's motion-planning solution, converted to control_mode; "corrector":
    # the scripted operator of structrl.envs.experts acting in control_mode (the only source
    # for a start the planner does not know, e.g. PlugCharger's in-hand start); "auto": the
    # corrector for in-hand starts, else the planner
    source: str = "auto"
    # corrector demos only: std of Gaussian noise added to the executed pos / rot actions while
    # the corrector's own, noise-free action is what is recorded (DART, Laskey et al. 2017): the
    # demos then also show how to get back from the states that small errors lead to
    action_noise: float = 0.0
    # record these sensor cameras (EnvSpec.cameras: "base", "hand") at image_size; () : state only
    cameras: tuple[str, ...] = ()
    image_size: int = 64

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        self.env_spec()  # validates task, mode, cameras and image size
        if self.num_demos < 1:
            raise ValueError(f"num_demos must be >= 1, got {self.num_demos}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.source not in ("auto", "planner", "corrector"):
            raise ValueError(f"source must be auto, planner or corrector, got {self.source!r}")
        if not self.action_noise >= 0:
            raise ValueError(f"action_noise must be >= 0, got {self.action_noise}")
        if self.action_noise > 0 and self.resolved_source != "corrector":
            raise ValueError("action_noise needs source='corrector' (the planner's open-loop plan cannot correct)")
        if self.resolved_source == "corrector":
            from structrl.envs.experts import CORRECTORS

            cls = CORRECTORS.get(self.task)
            if cls is None or cls.control_mode != self.control_mode:
                have = ", ".join(f"{t} ({c.control_mode})" for t, c in sorted(CORRECTORS.items()))
                raise ValueError(f"no scripted corrector for {self.task} in {self.control_mode!r} (have: {have})")
            return
        from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

        if self.task not in MP_SOLUTIONS:
            raise ValueError(f"ManiSkill has no motion-planning solution for {self.task!r}")
        if self.control_mode.endswith(FIXED_GRIPPER_SUFFIX) and self.task in IN_HAND_START_TASKS:
            raise ValueError(f"{self.task}'s planner starts from the table; {self.control_mode!r} starts in hand: "
                             "use source='corrector'")  # fmt: skip

    def env_spec(self, **overrides) -> EnvSpec:
        """The recorded env: rgb mode with the cameras when there are any, else state."""
        if self.cameras:
            overrides = {"obs_mode": "rgb", "cameras": self.cameras, "image_size": self.image_size, **overrides}
        return EnvSpec(task=self.task, control_mode=self.control_mode, **overrides)

    @property
    def resolved_source(self) -> str:
        if self.source != "auto":
            return self.source
        in_hand = self.control_mode.endswith(FIXED_GRIPPER_SUFFIX) and self.task in IN_HAND_START_TASKS
        return "corrector" if in_hand else "planner"


@dataclass
class Episode:
    seed: int
    obs: np.ndarray  # [L+1, S]
    actions: np.ndarray  # [L, D]
    rewards: np.ndarray  # [L]
    success: np.ndarray  # [L]
    images: dict[str, np.ndarray] | None = None  # camera -> uint8 [L+1, H, W, 3]

    @property
    def length(self) -> int:
        return len(self.actions)


class _StepRecorder:
    """Wraps a gym env and records every step that passes through it."""

    def __init__(self, env, cameras: tuple[str, ...] = ()) -> None:
        self._env = env
        self.cameras = cameras
        self._sensors = sensor_order(env) if cameras else []
        self.obs: list[np.ndarray] = []
        self.frames: dict[str, list[np.ndarray]] = {}
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.success: list[bool] = []
        self.done = False

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, **kwargs):
        obs, info = self._env.reset(**kwargs)
        self.obs, self.frames = [], {c: [] for c in self.cameras}
        self._record(obs)
        self.actions, self.rewards, self.success, self.done = [], [], [], False
        return obs, info

    def _record(self, obs) -> None:
        if not self.cameras:
            self.obs.append(_flat(obs))
            return
        self.obs.append(_flat(obs["state"]))
        rgb = _np(obs["rgb"])
        for camera, frame in split_cameras(rgb.reshape(rgb.shape[-3:]), self._sensors, self.cameras).items():
            self.frames[camera].append(frame)

    def images(self) -> dict[str, np.ndarray] | None:
        return {c: np.stack(x) for c, x in self.frames.items()} if self.cameras else None

    def step(self, action):
        out = self._env.step(action)
        obs, reward, terminated, _, info = out
        if not self.done:  # stop recording at the first success (or termination)
            self._record(obs)
            self.actions.append(np.asarray(_np(action), np.float32).reshape(-1))
            self.rewards.append(float(_np(reward).reshape(-1)[0]))
            succ = bool(_np(info.get("success", False)).reshape(-1)[0])
            self.success.append(succ)
            self.done = succ or bool(_np(terminated).reshape(-1)[0]) or len(self.actions) >= _RECORD_STEP_CAP
        return out


def _np(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _flat(obs) -> np.ndarray:
    return np.asarray(_np(obs), np.float32).reshape(-1)


class _Worker:
    """Per-process envs: the planner's (joint position), the replay source, the recorded target."""

    def __init__(self, cfg: DemoConfig) -> None:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401
        from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

        self.cfg = cfg
        self.solve = MP_SOLUTIONS[cfg.task]
        spec = cfg.env_spec(backend="cpu")
        self.fixed_gripper = cfg.control_mode.endswith(FIXED_GRIPPER_SUFFIX)

        def joint_env(**robot):
            return gym.make(
                cfg.task,
                obs_mode="none",
                control_mode="pd_joint_pos",
                sim_backend="physx_cpu",
                render_backend="none",
                max_episode_steps=_RECORD_STEP_CAP,
                **robot,
            )

        # the planner, the replay source and the recorded target share one robot (the wrist-camera
        # Panda for "hand", whose camera link weighs 0.564 kg at the hand): a joint path planned on
        # the bare Panda and replayed on it lags, and the conversion to end-effector actions then
        # repeats steps until it catches up; the source's state is copied into the target's,
        # articulation by name
        if "hand" in cfg.cameras:
            use_light_wrist_camera()  # the robot make_gym_env gives the target
        robot = {"robot_uids": WRIST_CAMERA_ROBOT} if "hand" in cfg.cameras else {}
        self.plan_env = _ActionLog(joint_env(**robot))
        self.source_env = joint_env(**robot)
        target, _ = make_gym_env(spec, max_episode_steps=_RECORD_STEP_CAP)
        self.target_env = _StepRecorder(target, cfg.cameras)

    def __call__(self, seed: int) -> Episode | None:
        from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

        try:
            self.plan_env.actions = []
            res = self.solve(self.plan_env, seed=seed, debug=False, vis=False)
        except Exception:  # the official solutions raise on some unreachable poses
            return None
        if res == -1 or not self.plan_env.actions:
            return None
        self.source_env.reset(seed=seed)
        self.target_env.reset(seed=seed)
        # Same seed, same initial state; copying it makes sure. The recorded first observation
        # stays the one reset returned: observing again after set_state_dict would report
        # contact-derived features (PickCube's is_grasped) of the previous episode's last state.
        self.target_env.unwrapped.set_state_dict(self.source_env.unwrapped.get_state_dict())
        from_pd_joint_pos(
            self.cfg.control_mode.removesuffix(FIXED_GRIPPER_SUFFIX),
            np.stack(self.plan_env.actions),
            self.source_env,
            self.target_env,
        )
        rec = self.target_env
        if not rec.success or not rec.success[-1]:
            return None
        actions = np.stack(rec.actions)
        if self.fixed_gripper:
            if not np.allclose(actions[:, -1], FIXED_GRIPPER_COMMAND, atol=1e-3):
                raise ValueError(
                    f"{self.cfg.task}'s motion-planned demos move the gripper; "
                    f"{self.cfg.control_mode!r} holds it fixed. Use the 7-D control mode for demos."
                )
            actions = actions[:, :-1]
        return Episode(
            seed=seed,
            obs=np.stack(rec.obs),
            actions=actions,
            rewards=np.asarray(rec.rewards, np.float32),
            success=np.asarray(rec.success, bool),
            images=rec.images(),
        )


class _CorrectorWorker:
    """Demos from the scripted operator, stepping the training control mode directly."""

    def __init__(self, cfg: DemoConfig) -> None:
        from structrl.envs.experts import CORRECTORS
        from structrl.envs.maniskill import ChunkedEnv

        self.corrector = CORRECTORS[cfg.task]()
        self.env = ChunkedEnv(cfg.env_spec(backend="cpu", max_episode_steps=_RECORD_STEP_CAP))
        self.max_steps = EnvSpec(task=cfg.task).horizon
        self.action_noise = cfg.action_noise

    def __call__(self, seed: int) -> Episode | None:
        from structrl.envs.experts import corrector_episode

        rng = np.random.default_rng([seed, 0xDA27])  # the noise of a seed's episode is reproducible
        ep = corrector_episode(self.env, self.corrector, seed, self.max_steps, action_noise=self.action_noise, rng=rng)
        if not ep["success"][-1]:
            return None
        return Episode(seed=seed, **ep)


class _ActionLog:
    """Records the joint-position actions the planner sends."""

    def __init__(self, env) -> None:
        self._env = env
        self.actions: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, **kwargs):
        return self._env.reset(**kwargs)

    def step(self, action):
        self.actions.append(np.asarray(_np(action), np.float32).reshape(-1))
        return self._env.step(action)


def _episode_source(cfg: DemoConfig) -> _Worker | _CorrectorWorker:
    return _CorrectorWorker(cfg) if cfg.resolved_source == "corrector" else _Worker(cfg)


def _produce(cfg: DemoConfig, seeds: list[int], out) -> None:
    """One worker process: builds its envs once, then puts (seed, episode or None, error or None)
    for each of its seeds, in order; the first error ends it."""
    try:
        source = _episode_source(cfg)
        for seed in seeds:
            out.put((seed, source(seed), None))
    except Exception as e:  # handed to the parent, which raises it where the seed is consumed
        out.put((None, None, e))


def iter_demos(cfg: DemoConfig) -> Iterator[tuple[int, Episode | None]]:
    """(seed, episode or None) in seed order; deterministic whatever the number of workers.

    With several workers, worker k takes every k-th seed and runs ahead of the consumer; the
    seeds are then read back round-robin, which is seed order. Stopping early (enough demos)
    terminates the workers.
    """
    seeds = list(range(cfg.seed, cfg.seed + (cfg.max_attempts or 5 * cfg.num_demos)))
    if cfg.workers == 1:
        source = _episode_source(cfg)
        for s in seeds:
            yield s, source(s)
        return
    ctx = mp.get_context("spawn")
    queues = [ctx.Queue() for _ in range(cfg.workers)]
    procs = [ctx.Process(target=_produce, args=(cfg, seeds[k :: cfg.workers], q), daemon=True)
             for k, q in enumerate(queues)]  # fmt: skip
    for p in procs:
        p.start()
    try:
        for i, expected in enumerate(seeds):
            seed, ep, error = _next_result(queues[i % cfg.workers], procs[i % cfg.workers])
            if error is not None:
                raise error
            assert seed == expected, (seed, expected)
            yield seed, ep
    finally:
        for p in procs:
            p.terminate()
        for p, q in zip(procs, queues, strict=True):
            p.join()
            q.close()


def _next_result(results, proc) -> tuple:
    """The next item a worker put, waiting as long as the worker lives (a worker that dies, say
    in a segfault of the planner, raises here instead of hanging)."""
    while True:
        try:
            return results.get(timeout=1.0)
        except queue.Empty:
            if not proc.is_alive():
                break
    try:  # what it put just before exiting
        return results.get(timeout=1.0)
    except queue.Empty:
        raise RuntimeError(f"a demo worker exited (code {proc.exitcode}) before its seeds were done") from None


def _check_replaceable(out_dir: Path, cfg: DemoConfig) -> None:
    manifest = out_dir / "manifest.json"
    if not manifest.exists():
        return
    try:
        old = json.loads(manifest.read_text()).get("config", {})
    except (OSError, ValueError, AttributeError):
        old = {}
    # a manifest from before a field existed holds that field's default
    old = {**{f.name: f.default for f in fields(DemoConfig)}, **old}
    new = json.loads(json.dumps(asdict(cfg)))  # as the manifest holds it (tuples as lists)
    differ = sorted(k for k in set(old) | set(new) if k != "workers" and old.get(k) != new.get(k))
    if differ:
        changes = ", ".join(f"{k}: {old.get(k)!r} there, {new.get(k)!r} here" for k in differ)
        raise FileExistsError(
            f"{out_dir} holds demos of another config ({changes}); choose another output directory or remove it"
        )


def generate_demos(
    cfg: DemoConfig,
    out_dir: str | Path,
    *,
    on_progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Generate `cfg.num_demos` successful demos into `out_dir` (atomically); returns it.

    Refuses, before any work, to replace a demo set that another config wrote there (say the
    planner's demos when this one asks for the corrector's); the same config regenerates it.
    """
    _check_replaceable(Path(out_dir), cfg)
    episodes: list[Episode] = []
    attempts = 0
    start = time.perf_counter()
    for _, ep in iter_demos(cfg):
        attempts += 1
        if ep is not None:
            episodes.append(ep)
        if on_progress is not None:
            on_progress(len(episodes), attempts)
        if len(episodes) == cfg.num_demos:
            break
    elapsed = time.perf_counter() - start
    if len(episodes) < cfg.num_demos:
        raise RuntimeError(
            f"only {len(episodes)} of {cfg.num_demos} demos succeeded in {attempts} attempts on {cfg.task}"
        )
    with atomic_dir(out_dir) as tmp:
        write_episodes(tmp, episodes, cfg)
        manifest = {
            "config": asdict(cfg),
            "num_demos": len(episodes),
            "attempts": attempts,
            "seconds": round(elapsed, 3),
            "demos_per_second": round(len(episodes) / elapsed, 3),
            "lengths": [ep.length for ep in episodes],
            "sha256": {name: sha256_file(tmp / name) for name in DEMO_FILES},
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return Path(out_dir)


def write_episodes(directory: Path, episodes: list[Episode], cfg: DemoConfig) -> None:
    import h5py

    with h5py.File(directory / "trajectory.h5", "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"traj_{i}")
            g.create_dataset("obs", data=ep.obs)
            g.create_dataset("actions", data=ep.actions)
            g.create_dataset("rewards", data=ep.rewards)
            g.create_dataset("success", data=ep.success)
            g.create_dataset("terminated", data=ep.success)
            g.create_dataset("truncated", data=np.zeros(ep.length, bool))
            for camera, frames in (ep.images or {}).items():
                g.create_dataset(f"{IMAGES_GROUP}/{camera}", data=frames, chunks=(1, *frames.shape[1:]),
                                 compression="gzip", compression_opts=IMAGE_GZIP_LEVEL, shuffle=True)  # fmt: skip
    env_info = {
        "env_id": cfg.task,
        "env_kwargs": {"control_mode": cfg.control_mode, "obs_mode": "rgb" if cfg.cameras else "state",
                       "sim_backend": "physx_cpu"},
    }  # fmt: skip
    if cfg.cameras:
        env_info |= {"cameras": list(cfg.cameras), "image_size": cfg.image_size, "instruction": instruction(cfg.task)}
    meta = {
        "env_info": env_info,
        "source_type": "motionplanning" if cfg.resolved_source == "planner" else "scripted_corrector",
        "episodes": [
            {
                "episode_id": i,
                "episode_seed": ep.seed,
                "reset_kwargs": {"seed": ep.seed},
                "control_mode": cfg.control_mode,
                "elapsed_steps": ep.length,
                "info": {"success": bool(ep.success[-1])},
            }
            for i, ep in enumerate(episodes)
        ],
    }
    (directory / "trajectory.json").write_text(json.dumps(meta, indent=2))
    stats = NormStats.fit(np.concatenate([ep.obs for ep in episodes]), np.concatenate([ep.actions for ep in episodes]))
    stats.save(directory / "stats.json")
