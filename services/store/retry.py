"""Riding out a Redis outage: capped exponential backoff, and a retrying caller built on it.

The training services keep their state (model, optimiser, the segment in hand) in memory and
Redis holds only what they exchange, so an outage is waited out rather than fatal: each Redis
operation of a run goes through `RedisRetry`, which logs, waits 0.1 s doubling to 5 s, and
tries the same operation again until Redis answers. The run pauses (no segment is pushed, no
update is made) and goes on where it was when Redis is back.

Only connection-level errors are retried. A command Redis rejects (wrong type, a script error)
is a bug and raises at once.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TypeVar

import redis

T = TypeVar("T")

# OSError: a socket error redis-py did not wrap (a reset connection during a read)
UNREACHABLE = (redis.ConnectionError, redis.TimeoutError, OSError)


class Backoff:
    """Delays of first_s, 2 first_s, ... capped at max_s; `reset()` after a success."""

    def __init__(self, first_s: float = 0.1, max_s: float = 5.0) -> None:
        if not 0 < first_s <= max_s:
            raise ValueError(f"need 0 < first_s <= max_s, got {first_s} and {max_s}")
        self.first_s, self.max_s = first_s, max_s
        self.delay_s = first_s

    def reset(self) -> None:
        self.delay_s = self.first_s

    def sleep(self) -> float:
        """Sleep the current delay, double the next one; returns the seconds slept."""
        slept = self.delay_s
        time.sleep(slept)
        self.delay_s = min(2 * self.delay_s, self.max_s)
        return slept


class RedisRetry:
    """Call `op()` until it gets through Redis: `retry(lambda: queue.push(...))`.

    `waited_s` totals the time spent waiting for Redis (a caller with its own deadline, the
    learner waiting for rollouts, leaves that time out); `on_retry` is called once per failed
    attempt (a metrics counter).
    """

    def __init__(
        self,
        what: str,
        *,
        log: logging.Logger | None = None,
        on_retry: Callable[[], None] | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        self.what = what
        self.log = log or logging.getLogger("structrl.redis")
        self.on_retry = on_retry
        self.backoff = backoff or Backoff()
        self.waited_s = 0.0
        self.retries = 0

    def __call__(self, op: Callable[[], T]) -> T:
        self.backoff.reset()
        while True:
            try:
                return op()
            except UNREACHABLE as e:
                self.retries += 1
                if self.on_retry is not None:
                    self.on_retry()
                self.log.warning("%s: Redis unreachable (%s); retrying in %.1f s", self.what, e, self.backoff.delay_s)
                self.waited_s += self.backoff.sleep()


class RedisUnreachableError(ValueError):
    """Redis did not answer when a command started. A ValueError: the command's Redis URL is one
    of its inputs, so the CLI reports it in one line, as it does a bad argument."""


def require_redis(url: str, *, source: str, timeout_s: float = 5.0) -> None:
    """Raise RedisUnreachableError naming `url` and where it came from unless Redis answers PING."""
    client = redis.Redis.from_url(url, socket_connect_timeout=timeout_s, socket_timeout=timeout_s)
    try:
        client.ping()
    except (redis.RedisError, OSError) as e:
        raise RedisUnreachableError(f"cannot reach Redis at {url} ({source}): {e}") from None
    finally:
        client.close()


__all__ = ["UNREACHABLE", "Backoff", "RedisRetry", "RedisUnreachableError", "require_redis"]
