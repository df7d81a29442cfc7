"""Dynamic batching of concurrent requests into one model call, off the event loop.

Requests queue on the event loop; one task forms batches and hands each to a single model
thread (`run_batch`), so the loop keeps accepting requests while the model runs. A batch is
whatever is queued when the model becomes free (up to `max_rows` observation rows), plus what
arrives within `max_wait_s` of its first request. With max_wait_s = 0 a lone request never
waits, and under load batches form naturally from the requests that queued during the last
forward; a small max_wait_s trades latency for larger batches.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any


@dataclass
class _Item:
    payload: Any
    rows: int
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


@dataclass(frozen=True)
class BatchInfo:
    """How a request was served: its wait for a batch and the batch's model time."""

    queue_s: float
    batch_requests: int


class DynamicBatcher:
    def __init__(
        self,
        run_batch: Callable[[list[Any]], list[Any]],
        *,
        max_rows: int,
        max_wait_s: float = 0.0,
        on_batch: Callable[[int, float], None] | None = None,
        thread_init: Callable[[], None] | None = None,
    ) -> None:
        if max_rows < 1 or max_wait_s < 0:
            raise ValueError(f"need max_rows >= 1 and max_wait_s >= 0, got {max_rows}, {max_wait_s}")
        self.run_batch = run_batch
        self.max_rows = max_rows
        self.max_wait_s = max_wait_s
        self.on_batch = on_batch  # (rows, seconds) after each model call
        self._queue: asyncio.Queue[_Item] | None = None
        self._carry: deque[_Item] = deque()
        self._task: asyncio.Task | None = None
        # One model thread: batches run one at a time, and weight swaps (under the engine's
        # lock) fall between them.
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="model", initializer=thread_init)

    async def start(self) -> None:
        self._queue = asyncio.Queue()
        self._task = asyncio.get_running_loop().create_task(self._loop())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self._executor.shutdown(wait=True)

    async def submit(self, payload: Any, rows: int) -> tuple[Any, BatchInfo]:
        """Queue one request of `rows` observation rows; returns (its result, how it was batched)."""
        if self._queue is None:
            raise RuntimeError("the batcher is not started")
        if not 1 <= rows <= self.max_rows:
            raise ValueError(f"a request must carry 1 to {self.max_rows} rows, got {rows}")
        item = _Item(payload, rows, asyncio.get_running_loop().create_future())
        await self._queue.put(item)
        return await item.future

    async def _next(self, timeout: float | None) -> _Item | None:
        if self._carry:
            return self._carry.popleft()
        assert self._queue is not None
        if timeout is None:
            return await self._queue.get()
        if timeout <= 0:
            try:
                return self._queue.get_nowait()
            except asyncio.QueueEmpty:
                return None
        try:
            return await asyncio.wait_for(self._queue.get(), timeout)
        except TimeoutError:
            return None

    async def _form(self) -> list[_Item]:
        first = await self._next(None)
        batch, rows = [first], first.rows
        deadline = time.perf_counter() + self.max_wait_s
        while rows < self.max_rows:
            item = await self._next(deadline - time.perf_counter())
            if item is None:
                break
            if rows + item.rows > self.max_rows:
                self._carry.appendleft(item)  # first in the next batch
                break
            batch.append(item)
            rows += item.rows
        return [it for it in batch if not it.future.done()]  # drop requests whose client left

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._form()
            if not batch:
                continue
            started = time.perf_counter()
            try:
                results = await loop.run_in_executor(self._executor, self.run_batch, [it.payload for it in batch])
            except Exception as e:  # the model failed: every request of the batch gets the error
                for it in batch:
                    if not it.future.done():
                        it.future.set_exception(e)
                continue
            if self.on_batch is not None:
                self.on_batch(sum(it.rows for it in batch), time.perf_counter() - started)
            for it, result in zip(batch, results, strict=True):
                if not it.future.done():
                    it.future.set_result((result, BatchInfo(started - it.enqueued, len(batch))))
