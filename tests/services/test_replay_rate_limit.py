"""The rate limiter between the robot's inserts and the learner's draws: its rule against a slow
reference, and the AWAC learner held back and released by it on a real redis-server."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.learner.awac import AWACLearnerConfig, AWACService
from services.store import ReplayBuffer
from services.store.rate_limit import RateLimit, RateLimiter
from structrl.learners.awac import AWACUpdateConfig

S, C, D = 6, 3, 7


def _allowed_by_loop(limit: RateLimit, batch: int, *, stored: int, inserts: int, samples: int) -> int:
    """Draws allowed now, one at a time: each must keep samples <= spi * max(inserts, min_size)."""
    if stored < limit.min_size:
        return 0
    k = 0
    while samples + (k + 1) * batch <= limit.samples_per_insert * max(inserts, limit.min_size):
        k += 1
    return k


@pytest.mark.parametrize(("min_size", "spi", "batch"), [(16, 8.0, 16), (1, 0.5, 4), (100, 256.0, 256), (5, 3.3, 7)])
def test_the_limiter_allows_what_a_draw_by_draw_check_allows_and_never_more(min_size, spi, batch):
    limiter = RateLimiter(RateLimit(min_size, spi), batch=batch)
    rng = np.random.default_rng(min_size)
    inserts = demos = samples = 0
    for _ in range(400):
        if rng.random() < 0.3:
            inserts += int(rng.integers(0, 20))
        if rng.random() < 0.05:
            demos += int(rng.integers(0, 10))
        state = limiter.state(stored=inserts + demos, inserts=inserts, samples=samples)
        want = _allowed_by_loop(limiter.limit, batch, stored=inserts + demos, inserts=inserts, samples=samples)
        assert state.due == want and state.blocked == (want == 0)
        assert state.reason == (None if want else ("min_size" if inserts + demos < min_size else "ratio"))
        samples += batch * int(rng.integers(0, state.due + 1))  # the learner takes some of what is allowed
        assert samples <= spi * max(inserts, min_size) or samples == 0
    with pytest.raises(ValueError, match="samples_per_insert"):
        RateLimit(1, 0.0)


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    return tiny_checkpoint("PickCube-v1", state_dim=S, action_dim=D, chunk_size=C, width=16, name="rl")


def _transitions(rng, n: int) -> dict[str, np.ndarray]:
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {"obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": f32(n, C, D), "rewards": f32(n, C),
            "steps": np.full(n, C, np.int32), "done": np.zeros(n, bool), "truncated": np.zeros(n, bool),
            "intervention": np.zeros(n, bool), "latent": f32(n, C, D), "latent_index": np.zeros(n, np.int64),
            "has_latent": np.ones(n, bool), "policy_version": np.ones(n, np.int64)}  # fmt: skip


def _until(predicate, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_the_learner_waits_for_the_minimum_size_and_the_ratio_and_goes_on_when_the_robot_inserts(
    checkpoint, tmp_path, redis_client, other_client
):
    cfg = AWACLearnerConfig(checkpoint=checkpoint, run_dir=str(tmp_path), batch_size=16, utd=0.5, min_transitions=16,
                            critic_warmup=10_000, checkpoint_every=10_000, metrics_port=None,
                            awac=AWACUpdateConfig(critic_hidden=16), memory_every_s=0.0)  # fmt: skip
    service = AWACService(cfg, client=redis_client, run_id="rl", replay="rl", capacity=40)
    metric = lambda name, **labels: service.metrics.registry.get_sample_value(name, labels)  # noqa: E731
    robot = ReplayBuffer(other_client, "rl-online", capacity=40)
    demos = ReplayBuffer(other_client, "rl-demo", capacity=40)
    rng = np.random.default_rng(0)
    stop = threading.Event()
    learner = threading.Thread(target=service.run, kwargs={"should_stop": stop.is_set, "idle_s": 0.02})
    learner.start()
    try:
        # too little data: held back for the minimum size
        demos.add(_transitions(rng, 8))
        _until(lambda: metric("structrl_awac_rate_limited", reason="min_size") == 1.0)
        time.sleep(0.3)
        assert service.learner.critic_updates == 0
        # 40 online transitions: samples_per_insert = utd x batch = 8 rows per insert, 320 rows, 20 draws
        robot.add(_transitions(rng, 40))
        _until(lambda: metric("structrl_awac_rate_limited", reason="ratio") == 1.0 and service.learner.critic_updates)
        time.sleep(0.5)  # blocked: no update beyond the ratio however long it waits
        assert service.learner.critic_updates == 20
        assert metric("structrl_awac_samples") == 320 and metric("structrl_awac_samples_per_insert") == 8.0
        assert metric("structrl_awac_max_samples_per_insert") == 8.0
        assert metric("structrl_awac_rate_limit_min_size") == 16
        assert metric("structrl_awac_rate_limited", reason="min_size") == 0.0
        waited = metric("structrl_awac_rate_limited_seconds_total")
        assert waited > 0.5
        # the robot inserts 10 more (the ring of 40 drops its 10 oldest): released for 10 x 8 / 16 = 5
        # more draws, then held again
        robot.add(_transitions(rng, 10))
        _until(lambda: service.learner.critic_updates == 25)
        time.sleep(0.5)
        assert service.learner.critic_updates == 25 and metric("structrl_awac_rate_limited", reason="ratio") == 1.0
        assert metric("structrl_awac_rate_limited_seconds_total") > waited
        # the memory gauges: bytes per buffer as the buffers report them, Redis's budget
        online_bytes = metric("structrl_replay_bytes", buffer="online")
        assert online_bytes == service.online.memory().bytes_used > 0
        assert metric("structrl_replay_capacity", buffer="online") == 40
        assert metric("structrl_replay_inserts", buffer="online") == 50
        assert metric("structrl_replay_size", buffer="online") == 40
        assert metric("structrl_replay_evicted", buffer="online") == 10  # FIFO: the oldest 10
        assert metric("structrl_replay_capacity_bytes", buffer="online") >= 40 * service.online.memory().record_bytes
        assert metric("structrl_redis_maxmemory_bytes") > 0 and metric("structrl_redis_oom_refusals") == 0
        assert metric("structrl_replay_sample_seconds_count") == 25
    finally:
        stop.set()
        learner.join(30)
    assert not learner.is_alive()
