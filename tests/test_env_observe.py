"""`ChunkedEnv` observes once per chunk: its own step (`_advance` + `_observe`) and `step_chunk`
against the ManiSkill gym env's `step`, run action by action on a second env from the same seed.

The reference observes after every action, the env under test only where a chunk returns, so
equal rewards, flags and observations (state and every camera's pixels, exactly: the CPU physics
and lavapipe are deterministic) mean that skipping the intermediate observations changed nothing.

The loop over several sub-envs (the GPU backend's) is checked on a scripted env: each sub-env's
observation must be the one at the step where it stopped.
"""

from __future__ import annotations

import numpy as np
import pytest

from structrl.envs.experts import PickCubeCorrector
from structrl.envs.maniskill import ChunkedEnv, EnvSpec


class Reference:
    """A ChunkedEnv stepped only through the gym env's own `step`, one action at a time."""

    def __init__(self, spec: EnvSpec) -> None:
        self.env = ChunkedEnv(spec)

    def reset(self, seed: int) -> dict:
        return self.env.reset(seed)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, bool]:
        env = self.env
        obs, reward, terminated, truncated, info = env._env.step(env._controller_action(action[None])[0])
        success = bool(np.asarray(info["success"]).reshape(-1)[0])
        terminated = bool(np.asarray(terminated).reshape(-1)[0]) and not env.spec.ignore_terminations
        return env._convert_obs(obs), float(np.asarray(reward).reshape(-1)[0]), terminated, \
            bool(np.asarray(truncated).reshape(-1)[0]), success  # fmt: skip


def assert_same_obs(got: dict, want: dict) -> None:
    np.testing.assert_array_equal(got["state"], want["state"])
    assert sorted(got.get("images", {})) == sorted(want.get("images", {}))
    for camera, frames in want.get("images", {}).items():
        np.testing.assert_array_equal(got["images"][camera], frames, err_msg=camera)


def run_both(spec: EnvSpec, seed: int, actions: np.ndarray, chunk: int) -> list[tuple]:
    """Each chunk's (ChunkResult, the reference's per-action records, its observation after the
    chunk), until an episode ends; the chunks are `actions` [L, D] cut `chunk` at a time."""
    out = []
    with ChunkedEnv(spec) as env:
        ref = Reference(spec)
        observed = []
        observe = env._observe
        env._observe = lambda info: observed.append(1) or observe(info)  # counts the renders
        try:
            assert_same_obs(env.reset(seed), ref.reset(seed))
            for start in range(0, len(actions), chunk):
                observed.clear()
                result = env.step_chunk(actions[start : start + chunk])
                assert len(observed) == 1, "one observation a chunk, where it returns"
                records, obs = [], None
                for a in actions[start : start + chunk]:
                    obs, *flags = ref.step(a)
                    records.append(flags)
                    if flags[1] or flags[2]:  # terminated or truncated: the chunk stops here
                        break
                out.append((result, records, obs))
                assert_same_obs(result.obs, obs)
                assert_same_obs(env._obs, obs)
                if result.terminated[0] or result.truncated[0]:
                    break
        finally:
            ref.env.close()
    return out


def check_chunks(chunks: list[tuple]) -> None:
    for result, records, _ in chunks:
        rewards = np.asarray([r[0] for r in records], np.float32)
        assert result.steps[0] == len(records)
        np.testing.assert_array_equal(result.rewards[0, : len(records)], rewards)
        assert result.terminated[0] == records[-1][1]
        assert result.truncated[0] == records[-1][2]
        assert result.success[0] == records[-1][3]
        assert result.success_once[0] == any(r[3] for r in records)


@pytest.mark.parametrize("obs_mode", ["state", "rgb"])
def test_chunks_cut_by_the_time_limit_match_the_gym_step(obs_mode):
    # 12 steps in chunks of 5: the limit falls inside the third chunk (after its second action)
    spec = EnvSpec(task="PushCube-v1", obs_mode=obs_mode, max_episode_steps=12, reward_mode="normalized_dense")
    actions = np.random.default_rng(0).uniform(-1, 1, (20, spec.groups.action_dim)).astype(np.float32)
    chunks = run_both(spec, seed=3, actions=actions, chunk=5)
    check_chunks(chunks)
    assert [len(records) for _, records, _ in chunks] == [5, 5, 2]
    assert chunks[-1][0].truncated[0] and not chunks[-1][0].terminated[0]


def _corrector_actions(spec: EnvSpec, seed: int, steps: int) -> np.ndarray:
    """The PickCube corrector's actions from `seed` on the reference, for `steps` steps past
    success (the env under test must stop where the reference first succeeds)."""
    ref = Reference(spec)
    try:
        ref.reset(seed)
        actions, succeeded = [], None
        for t in range(steps):
            a = np.asarray(PickCubeCorrector()(ref.env.sim), np.float32)
            actions.append(a)
            if ref.step(a)[4] and succeeded is None:
                succeeded = t
    finally:
        ref.env.close()
    assert succeeded is not None, "the corrector did not solve the seed"
    return np.stack(actions[: succeeded + 3])


@pytest.mark.parametrize(("obs_mode", "cameras"), [("state", ("base",)), ("rgb", ("base",)), ("rgb", ("base", "hand"))])
def test_chunks_ended_by_success_match_the_gym_step(obs_mode, cameras):
    # the corrector solves seed 0 in tens of steps; the chunks are cut so that it falls inside one
    spec = EnvSpec(task="PickCube-v1", obs_mode=obs_mode, cameras=cameras, max_episode_steps=100,
                   reward_mode="sparse")  # fmt: skip
    actions = _corrector_actions(EnvSpec(task="PickCube-v1", max_episode_steps=100, reward_mode="sparse"), 0, 100)
    success_at = len(actions) - 3
    chunk = 7 if success_at % 7 != 6 else 6  # not on a chunk's last action
    chunks = run_both(spec, seed=0, actions=actions, chunk=chunk)
    check_chunks(chunks)
    last = chunks[-1][0]
    assert last.terminated[0] and last.success[0] and last.rewards[0, last.steps[0] - 1] == 1.0
    assert last.steps[0] < chunk and len(chunks) == success_at // chunk + 1


def test_ignore_terminations_runs_past_success_like_the_gym_step():
    spec = EnvSpec(task="PickCube-v1", max_episode_steps=100, reward_mode="sparse", ignore_terminations=True)
    actions = _corrector_actions(EnvSpec(task="PickCube-v1", max_episode_steps=100, reward_mode="sparse"), 0, 100)
    chunks = run_both(spec, seed=0, actions=actions, chunk=7)
    check_chunks(chunks)
    assert sum(len(records) for _, records, _ in chunks) == len(actions)
    assert not any(result.terminated[0] for result, _, _ in chunks)
    assert any(result.success_once[0] for result, _, _ in chunks)


@pytest.mark.parametrize(
    ("task", "control_mode", "reward_mode"),
    [("StackCube-v1", "pd_ee_delta_pose", "normalized_dense"),
     ("PegInsertionSide-v1", "pd_ee_delta_pose", "normalized_dense"),
     ("PlugCharger-v1", "pd_ee_delta_pose+fixed_gripper", "sparse")],  # from its in-hand start; sparse only
)  # fmt: skip
def test_the_other_tasks_match_the_gym_step(task, control_mode, reward_mode):
    # the reward is computed without the observation: every supported task's reads only `info`
    spec = EnvSpec(task=task, control_mode=control_mode, max_episode_steps=12, reward_mode=reward_mode)
    actions = np.random.default_rng(1).uniform(-1, 1, (15, spec.groups.action_dim)).astype(np.float32)
    chunks = run_both(spec, seed=2, actions=actions, chunk=5)
    check_chunks(chunks)
    assert sum(len(records) for _, records, _ in chunks) == 12
    if reward_mode != "sparse":
        assert any(r[0] != 0 for _, records, _ in chunks for r in records)


class ScriptedEnv(ChunkedEnv):
    """Three sub-envs without a simulator: step t gives every row reward t, row i stops at
    `stops[i]` (terminated or truncated), and an observation records the step it was taken at."""

    def __init__(self, stops: list[tuple[int, str] | None]) -> None:
        self.spec = EnvSpec(num_envs=len(stops), backend="gpu")
        self.action_dim = 2
        self.stops = stops
        self.t = 0
        self.observed: list[int] = []
        self._obs = self._obs_at(0)

    def _obs_at(self, t: int) -> dict:
        n = self.spec.num_envs
        return {"state": np.full((n, 1), t, np.float32), "images": {"base": np.full((n, 2, 2, 3), t, np.uint8)}}

    def _advance(self, action: np.ndarray):
        self.t += 1
        ends = [s is not None and s[0] == self.t for s in self.stops]
        terminated = np.array([e and s[1] == "term" for e, s in zip(ends, self.stops, strict=True)])
        truncated = np.array([e and s[1] == "trunc" for e, s in zip(ends, self.stops, strict=True)])
        n = self.spec.num_envs
        return np.full(n, float(self.t), np.float32), terminated, truncated, terminated.copy(), {}

    def _observe(self, info: dict) -> dict:
        self.observed.append(self.t)
        self._obs = self._obs_at(self.t)
        return self._obs


def test_each_sub_env_returns_the_observation_where_it_stopped():
    env = ScriptedEnv([(2, "term"), (4, "trunc"), None])
    result = env.step_chunk(np.zeros((3, 5, 2), np.float32))
    assert env.observed == [2, 4, 5]  # where a row stopped and after the last action, nowhere else
    np.testing.assert_array_equal(result.obs["state"][:, 0], [2, 4, 5])
    np.testing.assert_array_equal(result.obs["images"]["base"][:, 0, 0, 0], [2, 4, 5])
    np.testing.assert_array_equal(env._obs["state"][:, 0], [5, 5, 5])  # every row's current state
    np.testing.assert_array_equal(result.steps, [2, 4, 5])
    np.testing.assert_array_equal(result.rewards, [[1, 2, 0, 0, 0], [1, 2, 3, 4, 0], [1, 2, 3, 4, 5]])
    np.testing.assert_array_equal(result.terminated, [True, False, False])
    np.testing.assert_array_equal(result.truncated, [False, True, False])
    np.testing.assert_array_equal(result.success, [True, False, False])


def test_a_chunk_that_every_sub_env_leaves_early_stops_at_the_last_one():
    env = ScriptedEnv([(3, "trunc"), (2, "term"), (3, "term")])
    result = env.step_chunk(np.zeros((3, 5, 2), np.float32))
    assert env.observed == [2, 3] and env.t == 3  # no action after every row stopped
    np.testing.assert_array_equal(result.obs["state"][:, 0], [3, 2, 3])
    np.testing.assert_array_equal(result.steps, [3, 2, 3])
    np.testing.assert_array_equal(result.reward, [6, 3, 6])
