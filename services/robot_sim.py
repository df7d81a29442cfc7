"""`structrl robot-sim`: a robot stand-in that drives a ManiSkill task only through the HTTP API.

It behaves like the robot side of the paper's real-world setup (App. E): at a fixed control
rate it asks the server for a chunk (POST /act), executes it step by step with actions clipped
to the controller's bounds and a workspace box, and posts every executed chunk as a transition
(POST /transitions). A scripted corrector (`structrl.envs.experts`) takes over like a
SpaceMouse operator: at a chunk boundary, with probability `intervention_rate`, it takes over
at a random step inside that chunk, discarding the policy's tail, and keeps control for
`intervention_chunks` chunks. Rewards are sparse (1 on success); a safety stop (the tool
leaving the workspace by more than a margin) ends an episode as a failure (terminal, zero
reward) and the time limit as a truncation; both transitions are kept as evidence. The ten
fastest successful episodes so far are also sent to the demo buffer.

A policy with named cameras (pi0 / pi0.5: `GET /v1/policy` lists them with their image size and
whether a prompt is required) gets the sensor cameras of the same names rendered at that size,
and the task's instruction as its prompt; its transitions carry the frames of both observations
and the prompt. `--camera-map POLICY=SENSOR` renders another sensor for a policy camera (an
imported openpi checkpoint's base_0_rgb from the base camera).

Faults: a server that does not answer is retried with backoff while the robot holds still, and
the next chunk is always requested for the current observation, so a chunk is never executed
twice. Transitions wait in memory until the server acknowledges them (transition ids make the
retries idempotent).

SIGTERM or SIGINT (Ctrl-C) stops it between chunks: the chunk in flight is executed to its end,
every executed chunk is posted, the report (--out) is written with `stopped_by`, and it exits with
status 0. While the server does not answer, or on a second signal, it stops at once.
"""

from __future__ import annotations

import heapq
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import httpx
import numpy as np

from services.process import StopSignals, stop_on_signals
from structrl.backoff import Backoff
from structrl.client import ChunkTransition, PolicyClient, PolicyServerError, transitions_batch


@dataclass(frozen=True)
class RobotSimConfig:
    """A robot stand-in: ManiSkill driven only through POST /act and /transitions, with a scripted corrector."""

    url: str = "http://127.0.0.1:8000"
    episodes: int = 10
    seed: int = 0  # episode seeds are seed, seed+1, ...
    control_hz: float = 20.0  # env steps per second (0: as fast as possible)
    intervention_rate: float = 0.1  # chance per chunk that the operator takes over
    intervention_chunks: int = 3  # chunks the operator keeps control for
    max_episode_steps: int | None = None
    workspace_low: tuple[float, float, float] = (-0.35, -0.35, 0.0)  # tool position box (m)
    workspace_high: tuple[float, float, float] = (0.35, 0.35, 0.45)
    safety_margin: float = 0.05  # beyond the box by this much: safety stop
    explore: bool = True
    send_every: int = 8  # chunks between transition posts (and at every episode end)
    run_name: str = "robot-sim"  # prefix of transition ids
    camera_map: tuple[str, ...] = ()  # POLICY_CAMERA=SENSOR (e.g. base_0_rgb=base); unmapped: the same name
    out: str | None = None
    timeout: float = 10.0

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.control_hz < 0 or self.send_every < 1 or self.intervention_chunks < 1:
            raise ValueError("episodes, send_every, intervention_chunks must be >= 1 and control_hz >= 0")
        if not 0 <= self.intervention_rate <= 1:
            raise ValueError(f"intervention_rate must be in [0, 1], got {self.intervention_rate}")
        if any(lo >= hi for lo, hi in zip(self.workspace_low, self.workspace_high, strict=True)):
            raise ValueError("workspace_low must be below workspace_high on every axis")
        camera_map(self.camera_map)

    def sensors(self, cameras: list[str]) -> dict[str, str]:
        """The sensor camera rendered for each of the served policy's cameras."""
        from structrl.envs.maniskill import CAMERA_SENSORS

        if cameras == ["rgb"]:
            raise ValueError("the served policy is the small decoder reading the rgb image, which the AWAC learner "
                             "cannot train on; robot-sim drives state policies and policies with named cameras "
                             "(pi0 / pi0.5)")  # fmt: skip
        mapped = camera_map(self.camera_map)
        unknown = sorted(set(mapped) - set(cameras))
        if unknown:
            raise ValueError(f"--camera-map names {unknown}, which the served policy does not read "
                             f"(it reads {cameras})")  # fmt: skip
        sensors = {c: mapped.get(c, c) for c in cameras}
        missing = sorted(c for c, s in sensors.items() if s not in CAMERA_SENSORS)
        if missing:
            raise ValueError(f"the served policy reads cameras {missing}, which are no sensor camera "
                             f"({sorted(CAMERA_SENSORS)}); map them with --camera-map POLICY=SENSOR")  # fmt: skip
        return sensors


def camera_map(pairs: tuple[str, ...]) -> dict[str, str]:
    """POLICY=SENSOR pairs as a dict; a malformed or repeated pair is a ValueError naming it."""
    out: dict[str, str] = {}
    for pair in pairs:
        policy, sep, sensor = pair.partition("=")
        if not sep or not policy or not sensor:
            raise ValueError(f"--camera-map: {pair!r} is not POLICY_CAMERA=SENSOR")
        if policy in out:
            raise ValueError(f"--camera-map: the policy camera {policy!r} is mapped twice")
        out[policy] = sensor
    return out


@dataclass
class _Pending:
    rows: list[ChunkTransition] = field(default_factory=list)


class RobotSim:
    def __init__(
        self, cmd: RobotSimConfig, client: PolicyClient, *, sleep=time.sleep, stop: StopSignals | None = None
    ) -> None:
        from structrl.envs.experts import CORRECTORS
        from structrl.envs.maniskill import ChunkedEnv, EnvSpec

        self.cmd = cmd
        self.client = client
        self.sleep = sleep
        self.stop = stop or StopSignals()  # checked between chunks (and between retries)
        # before the first call: a server that is not up yet is retried (and counted)
        self.stats = {"episodes": 0, "successes": 0, "chunks": 0, "intervened_chunks": 0, "safety_stops": 0,
                      "acknowledged": 0, "duplicates": 0, "act_retries": 0, "post_retries": 0}  # fmt: skip
        self.info = self._retry(client.policy)
        # a VLA's cameras rendered at its image size (policy camera -> sensor), and its prompt
        self.sensors = cmd.sensors(list(self.info.get("cameras") or []))
        self.prompt = bool(self.info.get("prompt_required"))
        observed = {}
        if self.sensors:
            observed = {"obs_mode": "rgb", "cameras": tuple(dict.fromkeys(self.sensors.values())),
                        "image_size": int(self.info["image_size"])}  # fmt: skip
        spec = EnvSpec(task=self.info["task"], control_mode=self.info["control_mode"],
                       max_episode_steps=cmd.max_episode_steps, reward_mode="sparse", **observed)  # fmt: skip
        # a corrector acts in one control mode (PlugCharger's assumes the in-hand start of its 6-D mode)
        corrector_cls = CORRECTORS.get(spec.task)
        if corrector_cls is not None and corrector_cls.control_mode != spec.control_mode:
            corrector_cls = None
        if cmd.intervention_rate > 0 and corrector_cls is None:
            available = sorted(f"{task} ({cls.control_mode})" for task, cls in CORRECTORS.items())
            raise ValueError(
                f"no scripted corrector for {spec.task} in control mode {spec.control_mode!r} "
                f"(available: {', '.join(available)}); use --intervention-rate 0"
            )
        self.corrector = corrector_cls() if corrector_cls is not None else None
        self.env = ChunkedEnv(spec)
        self.rng = np.random.default_rng(cmd.seed)
        self.low, self.high = np.asarray(cmd.workspace_low), np.asarray(cmd.workspace_high)
        self.pending = _Pending()
        self.fastest: list[tuple[int, int]] = []  # max-heap of (-steps, seed) of the 10 fastest successes

    # -- the network ------------------------------------------------------------------------
    def _retry(self, fn, *args, what: str = "act", **kwargs):
        """Call until the server answers (waits 0.1 s doubling to 2 s); client errors (4xx) are not retried."""
        backoff = Backoff(first_s=0.1, max_s=2.0)
        while True:
            try:
                return fn(*args, **kwargs)
            except PolicyServerError as e:
                if e.status < 500:
                    raise
            except httpx.TransportError:
                pass
            self.stats[f"{what}_retries"] += 1
            self.stop.check()  # a requested stop does not wait for the server
            backoff.sleep(self.sleep)

    def flush(self) -> None:
        """Post every unacknowledged transition (retrying until the server takes them)."""
        if not self.pending.rows:
            return
        batch = transitions_batch(self.pending.rows)
        reply = self._retry(self.client.send_transitions, batch, what="post")
        self.stats["acknowledged"] += reply["accepted"]
        self.stats["duplicates"] += reply["duplicates"]
        self.pending.rows = []

    # -- control ----------------------------------------------------------------------------
    def _frames(self, obs: dict) -> dict[str, np.ndarray] | None:
        """The policy's cameras' frames of this observation ([H, W, 3] uint8 each), or None."""
        if not self.sensors:
            return None
        return {camera: obs["images"][sensor][0].copy() for camera, sensor in self.sensors.items()}

    def _safe(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Clip to the controller's bounds; zero position deltas that push the tool out of the box.
        Returns (action, safety stop)."""
        action = np.clip(action, -1.0, 1.0)
        tcp = self.env.sim.agent.tcp.pose.p
        tcp = (tcp.cpu().numpy() if hasattr(tcp, "cpu") else np.asarray(tcp)).reshape(-1, 3)[0]
        outward = ((tcp <= self.low) & (action[:3] < 0)) | ((tcp >= self.high) & (action[:3] > 0))
        action[:3] = np.where(outward, 0.0, action[:3])
        m = self.cmd.safety_margin
        return action, bool(((tcp < self.low - m) | (tcp > self.high + m)).any())

    def episode(self, seed: int) -> dict:
        cmd, env = self.cmd, self.env
        obs = env.reset(seed)
        c, d = self.info["chunk_size"], self.info["action_dim"]
        steps = 0
        operator_left = 0
        success = terminated = truncated = stopped = interrupted = False
        rows: list[ChunkTransition] = []
        episode_rows: list[ChunkTransition] = []
        tick = time.monotonic()
        k = 0
        while not (terminated or truncated or stopped):
            if self.stop.requested:  # between chunks: the robot holds still
                interrupted = True
                break
            frames, prompt = self._frames(obs), (str(obs["prompt"][0]) if self.prompt else None)
            out = self._retry(self.client.act, obs["state"][0], explore=cmd.explore, seed=int(self.rng.integers(2**62)),
                              images=frames, prompt=prompt)  # fmt: skip
            chunk = out.action.reshape(c, d)
            tick = max(tick, time.monotonic())  # after a stall, do not rush through a backlog of steps
            start = None  # the step at which the operator takes over inside this chunk
            if operator_left > 0:
                start = 0
            elif self.corrector is not None and self.rng.random() < cmd.intervention_rate:
                start = int(self.rng.integers(0, c))
                operator_left = cmd.intervention_chunks
            executed = np.zeros((c, d), np.float32)
            rewards = np.zeros(c, np.float32)
            before = obs["state"][0].copy()
            n = 0
            for j in range(c):
                # the policy's tail after a takeover is discarded: the operator acts from here on
                a = self.corrector(env.sim)[:d] if start is not None and j >= start else chunk[j]
                a, stop = self._safe(np.asarray(a, np.float32))
                if stop:
                    stopped = True
                    break
                obs, r, term, trunc, succ = env.step(a[None])
                executed[j], rewards[j] = a, r[0]
                n += 1
                success, terminated, truncated = bool(succ[0]), bool(term[0]), bool(trunc[0])
                if cmd.control_hz > 0:
                    tick += 1.0 / cmd.control_hz
                    self.sleep(max(0.0, tick - time.monotonic()))
                if terminated or truncated:
                    break
            if operator_left > 0:
                operator_left -= 1
            if n == 0:  # a safety stop before the first step: nothing was executed
                break
            steps += n
            rows.append(ChunkTransition(
                obs=before, next_obs=obs["state"][0].copy(), action=executed, rewards=rewards, steps=n,
                done=terminated or stopped, truncated=truncated, latent=out.latent.reshape(c, d),
                latent_index=int(out.latent_index), intervention=start is not None,
                policy_version=out.policy_version, transition_id=f"{cmd.run_name}/seed{seed}/chunk{k}",
                images=frames, next_images=self._frames(obs), prompt=prompt,
            ))  # fmt: skip
            episode_rows.append(rows[-1])
            self.stats["chunks"] += 1
            self.stats["intervened_chunks"] += start is not None
            k += 1
            if len(rows) >= cmd.send_every and not (terminated or truncated or stopped):
                self.pending.rows.extend(rows)
                rows = []
                self.flush()
        if success and self._is_fastest(seed, steps):
            # the whole episode again, marked demo: the online buffer skips the ids it has
            rows = [replace(r, demo=True) for r in episode_rows]
        self.pending.rows.extend(rows)
        self.flush()
        if interrupted:  # not an episode: it neither succeeded nor failed
            return {"seed": seed, "success": False, "steps": steps, "safety_stop": False, "interrupted": True}
        self.stats["episodes"] += 1
        self.stats["successes"] += success
        self.stats["safety_stops"] += stopped
        return {"seed": seed, "success": success, "steps": steps, "safety_stop": stopped}

    def _is_fastest(self, seed: int, steps: int) -> bool:
        if len(self.fastest) < 10:
            heapq.heappush(self.fastest, (-steps, seed))
            return True
        if steps < -self.fastest[0][0]:
            heapq.heapreplace(self.fastest, (-steps, seed))
            return True
        return False

    def close(self) -> None:
        self.env.close()


def run_robot_sim(cmd: RobotSimConfig) -> dict:
    with stop_on_signals() as stop:
        result = _drive(cmd, stop)
        stop.check()
    return result


def _drive(cmd: RobotSimConfig, stop: StopSignals) -> dict:
    client = PolicyClient(cmd.url, token=os.environ.get("STRUCTRL_API_TOKEN"), timeout=cmd.timeout, retries=0)
    episodes = []
    try:
        sim = RobotSim(cmd, client, stop=stop)
        try:
            with stop.deferred():  # acted on between chunks (RobotSim.episode)
                for i in range(cmd.episodes):
                    e = sim.episode(cmd.seed + i)
                    if e.get("interrupted"):
                        break
                    episodes.append(e)
                    print(f"episode seed {e['seed']}: success {e['success']}, {e['steps']} steps"
                          f"{', safety stop' if e['safety_stop'] else ''}", flush=True)  # fmt: skip
        finally:
            sim.close()
    finally:
        client.close()
    result = {**sim.stats, "success_rate": sim.stats["successes"] / max(1, sim.stats["episodes"]),
              "episodes_detail": episodes, "stopped_by": stop.name}  # fmt: skip
    if cmd.out:
        Path(cmd.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cmd.out).write_text(json.dumps(result, indent=2))
    print(f"robot-sim: {sim.stats['successes']}/{sim.stats['episodes']} successes, {sim.stats['chunks']} chunks "
          f"({sim.stats['intervened_chunks']} with the operator), {sim.stats['acknowledged']} transitions "
          f"acknowledged")  # fmt: skip
    return result
