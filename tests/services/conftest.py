"""Fixtures for the store tests: one real redis-server per session, a flushed client per test."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import redis

from services.store import connect, local_redis_server


@pytest.fixture(scope="session")
def redis_url() -> Iterator[str]:
    """A private redis-server on a free 127.0.0.1 port for the whole session."""
    with local_redis_server() as url:
        yield url


@pytest.fixture
def redis_client(redis_url: str) -> Iterator[redis.Redis]:
    """A client on an empty database (FLUSHDB before each test)."""
    client = connect(redis_url)
    client.flushdb()
    try:
        yield client
    finally:
        client.close()


@pytest.fixture
def other_client(redis_url: str, redis_client: redis.Redis) -> Iterator[redis.Redis]:
    """A second client on the same database, for a writer thread beside the test's reader."""
    client = connect(redis_url)
    try:
        yield client
    finally:
        client.close()


@pytest.fixture(scope="session")
def sft_checkpoint(tmp_path_factory, pushcube_demos) -> str:
    """A tiny PushCube-v1 policy trained for a few steps on real demos."""
    from structrl.sft import ModelSize, SFTConfig, train_sft

    out = tmp_path_factory.mktemp("sft")
    return str(train_sft(SFTConfig(demos=str(pushcube_demos), out_dir=str(out), steps=5, batch_size=16,
                                   model=ModelSize(width=32, depth=1, heads=2))))  # fmt: skip
