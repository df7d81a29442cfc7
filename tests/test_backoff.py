"""The one retry schedule: doubling to a cap, reset after a success, any way of waiting."""

from __future__ import annotations

import asyncio
import time

import pytest

from structrl.backoff import Backoff


def test_each_delay_goes_to_the_waiting_function_doubling_up_to_the_cap():
    waited: list[float] = []
    b = Backoff(first_s=0.5, max_s=3.0)
    assert [b.sleep(waited.append) for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert waited == [0.5, 1.0, 2.0, 3.0, 3.0]  # what a stop event's wait(timeout) would have been given
    b.reset()
    assert b.sleep(waited.append) == 0.5
    with pytest.raises(ValueError, match="first_s"):
        Backoff(first_s=0.0, max_s=1.0)


def test_the_async_sleep_waits_its_delay_without_blocking_the_event_loop():
    async def main() -> tuple[list[float], float, int]:
        b = Backoff(first_s=0.05, max_s=0.1)
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0.005)

        task = asyncio.create_task(ticker())
        t0 = time.monotonic()
        delays = [await b.sleep_async() for _ in range(3)]
        elapsed = time.monotonic() - t0
        task.cancel()
        return delays, elapsed, ticks

    delays, elapsed, ticks = asyncio.run(main())
    assert delays == [0.05, 0.1, 0.1] and elapsed >= 0.25
    assert ticks >= 10  # the loop ran other work during the waits
