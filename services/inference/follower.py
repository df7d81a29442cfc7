"""Follow a training run's weight store and swap each new version into the engine.

A daemon thread waits for a newer version (pub/sub with polling as the fallback), loads it with
its checksum verified, and installs it; the engine swaps between batches. If Redis is
unreachable the server keeps serving its last good weights: the thread records the failure in
`Health` (which /readyz reports as degraded) and retries with `structrl.backoff.Backoff`
(0.1 s doubling to `max_backoff_s`; a stop request ends the wait).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import redis

from services.store import WeightStore, WeightStoreError
from structrl.backoff import Backoff

log = logging.getLogger("structrl.inference")


@dataclass
class Health:
    """What /readyz reports. Written by the follower and the transitions path, read by requests."""

    redis_ok: bool = True
    redis_error: str = ""
    weights_error: str = ""
    last_redis_ok: float = field(default_factory=time.time)

    def redis_failed(self, error: Exception) -> None:
        self.redis_ok = False
        self.redis_error = type(error).__name__  # no addresses on an unauthenticated probe; details go to the log

    def redis_succeeded(self) -> None:
        self.redis_ok = True
        self.redis_error = ""
        self.last_redis_ok = time.time()


class WeightFollower:
    def __init__(
        self,
        store: WeightStore,
        install: Callable[[int, dict, dict], bool],
        current: Callable[[], int],
        health: Health,
        *,
        poll_s: float = 1.0,
        max_backoff_s: float = 5.0,
        on_swap: Callable[[int], None] | None = None,
        on_error: Callable[[Exception], None] | None = None,
    ) -> None:
        self.store = store
        self.install = install
        self.current = current
        self.health = health
        self.poll_s = poll_s
        self.max_backoff_s = max_backoff_s
        self.on_swap = on_swap
        self.on_error = on_error
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="weight-follower", daemon=True)
        self._rejected: set[int] = set()  # versions that cannot be served (another architecture)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout)

    def step(self, timeout: float) -> bool:
        """Wait up to `timeout` for a newer version and install it; True if one was swapped in."""
        # a rejected version stays the newest until another is published: wait past it
        current = max(self.current(), max(self._rejected, default=-1))
        latest = self.store.wait_for_newer(current, timeout, poll_interval=min(self.poll_s, timeout))
        self.health.redis_succeeded()
        if latest is None or latest in self._rejected:
            return False
        version, tensors, config = self.store.load(latest)
        try:
            swapped = self.install(version, tensors, config)
        except ValueError as e:  # another architecture: never retried, the old weights stay
            self._rejected.add(version)
            self.health.weights_error = str(e)
            raise
        if swapped:
            self.health.weights_error = ""
            if self.on_swap is not None:
                self.on_swap(version)
        return swapped

    def _run(self) -> None:
        backoff = Backoff(first_s=min(0.1, self.max_backoff_s), max_s=self.max_backoff_s)
        while not self._stop.is_set():
            try:
                self.step(self.poll_s)
                backoff.reset()
            except (redis.RedisError, OSError) as e:
                self.health.redis_failed(e)
                log.warning("weight store unreachable (serving version %s): %s", self.current(), e)
                backoff.sleep(self._stop.wait)
            except (WeightStoreError, ValueError) as e:
                if self.on_error is not None:
                    self.on_error(e)
                log.error("could not swap in new weights (serving version %s): %s", self.current(), e)
                self._stop.wait(self.poll_s)
