"""Riding out a Redis outage: a retrying caller on the capped exponential `Backoff`.

The training services keep their state (model, optimiser, the segment in hand) in memory and
Redis holds only what they exchange, so an outage is waited out rather than fatal: each Redis
operation of a run goes through `RedisRetry`, which logs, waits 0.1 s doubling to 5 s, and
tries the same operation again until Redis answers. The run pauses (no segment is pushed, no
update is made) and goes on where it was when Redis is back.

Only connection-level errors are retried. A command Redis rejects (wrong type, a script error)
is a bug, and a refused login (a rotated password, a revoked ACL) needs a person: both raise at
once.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TypeVar
from urllib.parse import urlsplit, urlunsplit

import redis
import redis.exceptions

from structrl.backoff import Backoff

T = TypeVar("T")

# what "Redis is unreachable" looks like through redis-py (it wraps socket errors in these)
UNREACHABLE = (redis.ConnectionError, redis.TimeoutError)
# ConnectionError subclasses that a retry cannot cure (a rotated password, a revoked ACL)
_REFUSED = (redis.exceptions.AuthenticationError, redis.exceptions.AuthorizationError)


class RedisRetry:
    """Call `op()` until it gets through Redis: `retry(lambda: queue.push(...))`.

    `waited_s` totals the time from an operation's first failure to the start of its
    successful attempt (a caller with its own deadline, the learner waiting for rollouts, leaves
    that time out); `on_retry` is called once per failed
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
        first_failure = None
        while True:
            attempt = time.monotonic()
            try:
                result = op()
            except _REFUSED:
                raise
            except UNREACHABLE as e:
                if first_failure is None:
                    first_failure = time.monotonic()
                self.retries += 1
                if self.on_retry is not None:
                    self.on_retry()
                self.log.warning("%s: Redis unreachable (%s); retrying in %.1f s", self.what, e, self.backoff.delay_s)
                self.backoff.sleep()
                continue
            if first_failure is not None:  # failed attempts (connect timeouts) and sleeps, to this attempt
                self.waited_s += attempt - first_failure
            return result


class RedisUnreachableError(ValueError):
    """Redis did not answer when a command started. A ValueError: the command's Redis URL is one
    of its inputs, so the CLI reports it in one line, as it does a bad argument."""


def require_redis(url: str, *, source: str, timeout_s: float = 5.0) -> None:
    """Raise RedisUnreachableError naming `url` and where it came from unless Redis answers PING."""
    client = redis.Redis.from_url(url, socket_connect_timeout=timeout_s, socket_timeout=timeout_s)
    try:
        client.ping()
    except (redis.RedisError, OSError) as e:
        raise RedisUnreachableError(f"cannot reach Redis at {redact(url)} ({source}): {e}") from None
    finally:
        client.close()


def redact(url: str) -> str:
    """`url` with its password replaced by ***, for messages and logs."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return urlunsplit(parts._replace(netloc=netloc))


__all__ = ["UNREACHABLE", "Backoff", "RedisRetry", "RedisUnreachableError", "redact", "require_redis"]
