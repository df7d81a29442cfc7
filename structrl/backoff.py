"""Capped exponential backoff: the one retry schedule of every loop that waits out a failure.

Delays run first_s, 2 first_s, 4 first_s, ... capped at max_s, and start again at first_s after
`reset()` (a success). The caller chooses how to wait: `sleep()` blocks the thread,
`sleep_async()` yields to the event loop, and `sleep(wait)` hands the delay to another waiting
function (`threading.Event.wait`, so a stop request ends the wait; an injected clock in tests).
Standard library only: the robot-side client imports it.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


class Backoff:
    """Delays of first_s, 2 first_s, ... capped at max_s; `reset()` after a success."""

    def __init__(self, first_s: float = 0.1, max_s: float = 5.0) -> None:
        if not 0 < first_s <= max_s:
            raise ValueError(f"need 0 < first_s <= max_s, got {first_s} and {max_s}")
        self.first_s, self.max_s = first_s, max_s
        self.delay_s = first_s

    def reset(self) -> None:
        self.delay_s = self.first_s

    def next_delay(self) -> float:
        """The current delay; the one after it doubles (up to max_s)."""
        delay = self.delay_s
        self.delay_s = min(2 * self.delay_s, self.max_s)
        return delay

    def sleep(self, wait: Callable[[float], object] = time.sleep) -> float:
        """Wait the current delay with `wait(seconds)`, double the next one; returns the delay."""
        delay = self.next_delay()
        wait(delay)
        return delay

    async def sleep_async(self) -> float:
        """`sleep()` for a coroutine: the event loop runs on while this one waits."""
        delay = self.next_delay()
        await asyncio.sleep(delay)
        return delay


__all__ = ["Backoff"]
