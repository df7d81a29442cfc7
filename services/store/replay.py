"""Durable replay buffers in Redis for off-policy learning, and 50/50 online/demo mixing.

A buffer is a ring of `capacity` transitions in fixed-size binary records. Without camera images
the records sit many to a Redis string (a block), so a write of n transitions is a few
SETRANGEs and no key or decode exists per transition; a transition with images
(`obs_images/<camera>`, services/store/images.py) is one value per slot, its record followed by
its encoded images. The keys and the add script are in services/store/replay_layout.py.

Each add is one Lua script call: the schema and capacity checks, the memory-budget check, the id
lookups and all writes happen atomically, and a rejected add writes nothing. Ids are checked
record by record as if added one at a time: an id is known while its transition is stored.

A draw reads both buffers' counters and schemas in one MGET and picks slot floor(u * size) for
uniform u in [0, 1) from the caller's generator, with the sizes of that read. Records come from
the sampler's copy of the blocks (`Mirror`), which the same draw brings up to date with one
GETRANGE per block of the transitions added since the last draw (sequential reads, no per-row
command), so a draw is one round trip plus one when the buffers grew, and the rows are gathered
by numpy from the copy. Redis stays the only durable state: a restarted sampler reads the
blocks again. Buffers with images are drawn with one MGET of the chosen slots' values (record
and images together, so the two always belong to one transition). A draw repeated with the
same generator state and the same stored transitions returns the same rows. `PrefetchSampler`
makes the same draws, each on a background thread while the caller works on the one before.

Memory: a write that would take Redis past its `maxmemory` (used_memory + what the write adds:
new blocks, values, ids) is refused with an `OOM` error before anything is written and raises
`ReplayMemoryError`; Redis counts it in `errorstat_OOM` (services/store/memory.py).

How durable the data is depends on Redis's persistence (AOF): the scripts replicate as their
effects, so the AOF holds plain SETRANGE / SET / HSET commands. The scripts build keys from a
prefix, so they target a standalone (or replicated) Redis, not Redis Cluster.
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import redis
import redis.exceptions

from services.store.images import ImageCodec, image_camera
from services.store.keys import check_name, key
from services.store.replay_layout import ADD_LUA, Layout, Mirror, ReplayMemory, describe_mismatch
from services.store.serialize import Schema
from structrl.wire import DTYPES


class ReplayMemoryError(redis.exceptions.OutOfMemoryError):
    """A replay write refused because Redis would pass its `maxmemory`: nothing of it was written."""


class ReplayBuffer:
    """A ring of `capacity` transitions in Redis, sampled uniformly. `client` returns bytes.

    `image_codecs` names the codec per camera for writers; a camera not named is written with the
    codec the buffer already stores it in, or Zstandard in a new buffer;
    `decode_threads` decodes a draw's images on that many threads.
    """

    def __init__(
        self,
        client: redis.Redis,
        name: str,
        *,
        capacity: int,
        max_call_bytes: int = 64 << 20,
        image_codecs: Mapping[str, ImageCodec] | None = None,
        decode_threads: int = 1,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.name = check_name("buffer name", name)
        self.capacity = capacity
        self.max_call_bytes = max_call_bytes
        self.image_codecs = dict(image_codecs or {})
        self.decode_threads = decode_threads
        self.refused = 0  # writes this object had refused for Redis's memory budget
        self._client = client
        self._add = client.register_script(ADD_LUA)
        self._prefix = key("replay", name)
        names = ("inserts", "schema", "ids", "slot_ids", "capacity", "value_bytes")
        self._keys = [f"{self._prefix}:{k}" for k in names]
        stored = client.get(self._keys[4])
        if stored is not None and int(stored) != capacity:
            raise ValueError(f"replay buffer {name!r} was created with capacity {int(stored)}, not {capacity}")
        self._stored_layout: Layout | None = None  # the stored schema's, once read
        self._mirror: Mirror | None = None
        self._writers: dict[tuple, Layout] = {}  # layouts of what this object writes, by schema

    # -- schema -----------------------------------------------------------------------------
    def _observe(self, text: bytes | None) -> Layout | None:
        """The layout of the stored schema `text` (None: no schema, an empty buffer), kept while
        the text stays the same; a changed text (a clear() and a new first add elsewhere) starts over."""
        current = self._stored_layout
        if text is None:
            self._stored_layout = self._mirror = None
        elif current is None or current.text != text:
            layout = Layout.parse(text, self.name, threads=self.decode_threads)
            if layout.capacity != self.capacity:
                raise ValueError(f"replay buffer {self.name!r} was created with capacity {layout.capacity}, "
                                 f"not {self.capacity}")  # fmt: skip
            self._stored_layout, self._mirror = layout, None
        return self._stored_layout

    def _check(self, layout: Layout) -> None:
        stored = self._stored_layout
        if stored is None or stored.text != layout.text:  # unknown yet, or a clear() by another process
            stored = self._observe(self._client.get(self._keys[1]))
        if stored is not None and stored.text != layout.text:
            raise ValueError(f"replay buffer {self.name!r}: {layout.mismatch(stored)}")

    def _layout_of(self, arrays: dict[str, np.ndarray], *, batched: bool) -> Layout:
        schema: Schema = {}
        for k, a in arrays.items():
            if a.dtype.name not in DTYPES:
                raise ValueError(f"field {k!r}: dtype {a.dtype} is not supported (allowed: {', '.join(DTYPES)})")
            shape = tuple(a.shape[1:] if batched else a.shape)
            if image_camera(k) and (a.dtype != np.uint8 or len(shape) != 3 or shape[2] != 3):
                raise ValueError(f"field {k!r}: an image field holds uint8 [H, W, 3], got {a.dtype}{list(shape)}")
            schema[k] = (a.dtype.name, shape)
        # one layout (record packing, image coder) per distinct schema this object writes
        cache_key = tuple(sorted(schema.items()))
        if cache_key not in self._writers:
            # a camera this writer names no codec for is written as the buffer already stores it
            # (a buffer made with PNG stays PNG), else with the default codec
            cameras = [k for k in schema if image_camera(k)]
            stored = self._stored_layout
            if cameras and stored is None and not all(image_camera(k) in self.image_codecs for k in cameras):
                stored = self._observe(self._client.get(self._keys[1]))
            kept = stored.codecs if stored is not None else {}
            codecs = {k: self.image_codecs.get(image_camera(k)) or kept.get(k) or ImageCodec() for k in cameras}
            self._writers[cache_key] = Layout(schema, codecs, self.capacity, threads=self.decode_threads)
        return self._writers[cache_key]

    # -- writes -----------------------------------------------------------------------------
    @staticmethod
    def _batched(transitions: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
        if not transitions:
            raise ValueError("transitions must hold at least one field")
        arrays = {k: np.asarray(v) for k, v in transitions.items()}
        lengths = {k: (a.shape[0] if a.ndim else None) for k, a in arrays.items()}
        n = next(iter(lengths.values()))
        for k, length in lengths.items():
            if length is None:
                raise ValueError(f"field {k!r}: a 0-d array has no leading transition axis")
            if length != n:
                raise ValueError(f"field {k!r}: {length} transitions, but {next(iter(lengths))!r} has {n}")
        return arrays, n

    def add(self, transitions: dict[str, np.ndarray]) -> int:
        """Append transitions (leading axis = transitions); return the insert counter afterwards.

        Every field must have the same leading length; the per-transition dtypes and shapes
        must match the buffer's (fixed by the first add). On any mismatch ValueError names the
        field and nothing is written; a write past Redis's memory budget raises ReplayMemoryError.
        """
        arrays, n = self._batched(transitions)
        layout = self._layout_of(arrays, batched=True)
        self._check(layout)
        if n == 0:
            return self.inserts()
        return self._add_records(layout, arrays, n, None)[0]

    def add_many_idempotent(self, transition_ids: list[str], transitions: dict[str, np.ndarray]) -> list[bool]:
        """Add a batch (leading axis = transitions) keyed by one id each; returns which were new.

        A transition whose id was already ingested (or repeats an earlier id of the batch) is
        skipped. Validation happens before anything is written, so a ValueError writes nothing.
        A batch within `max_call_bytes` is one atomic script call; a larger one is split, and a
        failure between calls leaves a prefix written, which a retry with the same ids completes.
        """
        arrays, n = self._batched(transitions)
        if len(transition_ids) != n:
            raise ValueError(f"{len(transition_ids)} transition ids for {n} transitions")
        for tid in transition_ids:
            if not isinstance(tid, str) or not tid:
                raise ValueError(f"transition ids must be non-empty str, got {tid!r}")
        layout = self._layout_of(arrays, batched=True)
        self._check(layout)
        if n == 0:
            return []
        return self._add_records(layout, arrays, n, list(transition_ids))[1]

    def add_idempotent(self, transition_id: str, transition: dict[str, np.ndarray]) -> bool:
        """Add one transition (no leading axis) unless `transition_id` was already ingested.

        Returns False and writes nothing for a known id. Ids are remembered as long as their
        transition is in the ring: once its slot is overwritten the id may be ingested again.
        """
        if not isinstance(transition_id, str) or not transition_id:
            raise ValueError(f"transition_id must be a non-empty str, got {transition_id!r}")
        if not transition:
            raise ValueError("transition must hold at least one field")
        arrays = {k: np.asarray(v) for k, v in transition.items()}
        layout = self._layout_of(arrays, batched=False)
        self._check(layout)
        return self._add_records(layout, {k: v[None] for k, v in arrays.items()}, 1, [transition_id])[1][0]

    def _add_records(
        self, layout: Layout, arrays: dict[str, np.ndarray], n: int, ids: list[str] | None
    ) -> tuple[int, list[bool]]:
        r = layout.record.record_bytes
        blob = layout.record.pack(arrays)
        values = None
        if layout.images is not None:  # record and images together, one value per slot
            images = layout.images.encode_rows(arrays, range(n))
            values = [blob[i * r : (i + 1) * r] + images[i] for i in range(n)]
        # Several script calls for a large batch keep each command well under Redis's query
        # buffer limit; every call carries the same, already validated schema.
        sizes = np.full(n, r, np.int64) if values is None else np.fromiter(map(len, values), np.int64, n)
        if ids is not None:
            sizes += np.fromiter(map(len, ids), np.int64, n)
        ends = np.cumsum(sizes)
        inserts, flags, start = 0, [], 0
        while start < n:
            # the rows up to max_call_bytes past this call's start, and at least one
            budget = (ends[start - 1] if start else 0) + self.max_call_bytes
            stop = max(start + 1, int(np.searchsorted(ends, budget, side="right")))
            part_ids = [] if ids is None else ids[start:stop]
            records = b"" if values is not None else blob[start * r : stop * r]
            args = [self.capacity, layout.text, f"{self._prefix}:", len(part_ids), stop - start, r,
                    layout.block_slots, int(values is not None), records, *part_ids,
                    *([] if values is None else values[start:stop])]  # fmt: skip
            inserts, written = self._write(layout, args)
            flags += written
            start = stop
        return inserts, flags

    def _write(self, layout: Layout, args: list) -> tuple[int, list[bool]]:
        """One atomic script call; returns (inserts afterwards, written flag per record)."""
        try:
            reply = self._add(keys=self._keys, args=args)
        except redis.exceptions.OutOfMemoryError as e:
            self.refused += 1
            raise ReplayMemoryError(f"replay buffer {self.name!r}: {e}") from None
        status, value = reply[0], reply[1]
        if status == -1:  # another writer fixed a different schema first
            stored = self._observe(value)
            raise ValueError(f"replay buffer {self.name!r}: {layout.mismatch(stored)}")
        if status == -2:
            raise ValueError(f"replay buffer {self.name!r} was created with capacity {int(value)}, not {self.capacity}")
        return int(value), [f == ord("1") for f in reply[2]]

    # -- reads ------------------------------------------------------------------------------
    def inserts(self) -> int:
        """How many transitions were ever added (including overwritten ones)."""
        return int(self._client.get(self._keys[0]) or 0)

    def size(self) -> int:
        """How many transitions are stored now: min(inserts, capacity)."""
        return min(self.inserts(), self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`n` transitions drawn uniformly with replacement from the stored slots, stacked [n, ...]."""
        return _draw([self], [n], rng, name=f"replay buffer {self.name!r} is")[0]

    def rows(self, slots: np.ndarray | list[int]) -> dict[str, np.ndarray]:
        """The transitions at `slots`, stacked [len(slots), ...]. Slot k % capacity holds the k-th
        transition added while it is stored, so `rows(range(size()))` is the whole ring."""
        slots = np.asarray(slots, np.int64).reshape(-1)
        inserts, layouts, sizes = _read_state([self])
        if len(slots) == 0 or layouts[0] is None:
            raise ValueError(f"replay buffer {self.name!r}: no rows to read (empty, or no slots asked)")
        if slots.min() < 0 or slots.max() >= sizes[0]:
            raise ValueError(f"replay buffer {self.name!r}: slots must lie in [0, {sizes[0]}), got {slots.tolist()}")
        return _gather([self], [0], inserts, [slots], layouts)

    def memory(self) -> ReplayMemory:
        """Transitions and bytes held now (two round trips; for gauges, not for every step)."""
        inserts, text, value_bytes = self._client.mget(self._keys[0], self._keys[1], self._keys[5])
        layout = self._observe(text)
        size = min(int(inserts or 0), self.capacity)
        if layout is None:
            return ReplayMemory(self.capacity, size, 0, 0, 0, 0)
        r, b = layout.record.record_bytes, layout.block_slots
        blocks = 0 if layout.images is not None else sum(min(b, self.capacity - i * b) for i in range(-(-size // b)))
        pipe = self._client.pipeline(transaction=False)
        for k in (self._keys[2], self._keys[3]):
            pipe.memory_usage(k)
        index = sum(int(v or 0) for v in pipe.execute())
        return ReplayMemory(self.capacity, size, r, blocks * r, int(value_bytes or 0), index)

    def clear(self) -> None:
        """Delete every key of this buffer (its data, counter, schema and ids)."""
        batch = []
        for k in self._client.scan_iter(match=f"{self._prefix}:*", count=1000):
            batch.append(k)
            if len(batch) == 1000:
                self._client.unlink(*batch)
                batch = []
        if batch:
            self._client.unlink(*batch)
        self._stored_layout = self._mirror = None


@dataclass(frozen=True)
class Draw:
    """A minibatch and the insert counters read with it."""

    batch: dict[str, np.ndarray]
    rows: tuple[int, ...]  # rows per buffer, in the batch's order
    inserts: tuple[int, ...]  # each buffer's insert counter at the draw


def _draw(buffers: list[ReplayBuffer], wanted: list[int], rng: np.random.Generator, *, name: str) -> tuple:
    """`wanted[i]` rows from `buffers[i]` (see the module docstring); the rows wanted from an empty
    buffer come from the first non-empty one. Returns (batch, rows per buffer, inserts per buffer)."""
    total = sum(wanted)
    if total < 1:
        raise ValueError(f"n must be >= 1, got {total}")
    inserts, layouts, sizes = _read_state(buffers)
    if not any(sizes):
        raise ValueError(f"{name} empty")
    rows = list(wanted)
    for i, size in enumerate(sizes):
        if size == 0 and rows[i]:
            j = next(j for j, s in enumerate(sizes) if s)
            rows[j], rows[i] = rows[j] + rows[i], 0
    used = [i for i, k in enumerate(rows) if k]
    layout = layouts[used[0]]
    for i in used[1:]:
        # capacities and image codecs may differ (each buffer's frames are decoded with its own)
        if layouts[i].fields != layout.fields or set(layouts[i].codecs) != set(layout.codecs):
            pair = f"{buffers[used[0]].name!r} vs {buffers[i].name!r}"
            raise ValueError(f"online and demo buffers hold different fields ({pair}): "
                             f"{describe_mismatch(layouts[i].fields, layout.fields)}")  # fmt: skip
    u = rng.random(total)
    slots, start = [], 0
    for i, k in enumerate(rows):
        slots.append(np.minimum((u[start : start + k] * sizes[i]).astype(np.int64), sizes[i] - 1))
        start += k
    return _gather(buffers, used, inserts, slots, layouts), tuple(rows), tuple(inserts)


def _read_state(buffers: list[ReplayBuffer]) -> tuple[list[int], list[Layout | None], list[int]]:
    """(inserts, stored layouts, sizes) of the buffers, in one MGET."""
    raw = buffers[0]._client.mget([k for b in buffers for k in (b._keys[0], b._keys[1])])  # noqa: SLF001
    inserts = [int(raw[2 * i] or 0) for i in range(len(buffers))]
    layouts = [b._observe(raw[2 * i + 1]) for i, b in enumerate(buffers)]  # noqa: SLF001
    sizes = [min(i, b.capacity) if lay is not None else 0 for i, b, lay in zip(inserts, buffers, layouts, strict=True)]
    return inserts, layouts, sizes


def _gather(buffers: list[ReplayBuffer], used: list[int], inserts: list[int], slots: list, layouts: list) -> dict:
    """The rows at `slots[i]` of each used buffer i, in that order, as one batch."""
    layout = layouts[used[0]]
    if layout.images is None:
        return layout.record.columns(np.concatenate(_mirror_rows(buffers, used, inserts, slots)))
    return _value_rows(buffers, used, slots, layouts)


def _mirror_rows(buffers: list[ReplayBuffer], used: list[int], inserts: list[int], slots: list[np.ndarray]) -> list:
    """The records at `slots` of each used buffer, from its mirror, synced first (one pipeline)."""
    plans = []
    pipe = buffers[0]._client.pipeline(transaction=False)  # noqa: SLF001
    for i in used:
        buf = buffers[i]
        if buf._mirror is None:  # noqa: SLF001
            buf._mirror = Mirror(buf._stored_layout)  # noqa: SLF001
        mirror = buf._mirror  # noqa: SLF001
        ranges = mirror.ranges(inserts[i])
        r = mirror.layout.record.record_bytes
        for blk, s, e in ranges:
            off = (s - blk * mirror.layout.block_slots) * r
            pipe.getrange(f"{buf._prefix}:block:{blk}", off, off + (e - s) * r - 1)  # noqa: SLF001
        plans.append((mirror, ranges, inserts[i]))
    chunks = iter(pipe.execute()) if any(p[1] for p in plans) else iter(())
    for mirror, ranges, count in plans:
        r = mirror.layout.record.record_bytes
        for _, s, e in ranges:
            chunk = next(chunks)
            if len(chunk) != (e - s) * r:  # slots below the size are never deleted: outside interference
                raise RuntimeError(f"replay buffer: records of slots [{s}, {e}) are missing")
            mirror.data[s * r : e * r] = np.frombuffer(chunk, np.uint8)
        mirror.synced = count
    return [buffers[i]._mirror.rows[slots[i]] for i in used]  # noqa: SLF001


def _value_rows(buffers: list[ReplayBuffer], used: list[int], slots: list[np.ndarray], layouts: list) -> dict:
    """The transitions at `slots` of buffers with images: one MGET of the distinct slots' values,
    each decoded once however often it was drawn, with its buffer's codecs."""
    keys, inverse, spans, offset = [], [], [], 0
    for i in used:
        distinct, where = np.unique(slots[i], return_inverse=True)
        keys += [f"{buffers[i]._prefix}:slot:{s}" for s in distinct.tolist()]  # noqa: SLF001
        inverse.append(where + offset)
        spans.append((layouts[i], offset, offset + len(distinct)))
        offset += len(distinct)
    values = buffers[0]._client.mget(keys)  # noqa: SLF001
    r = layouts[used[0]].record.record_bytes
    for k, v in zip(keys, values, strict=True):
        if v is None or len(v) < r:
            raise RuntimeError(f"replay: {k} is missing")
    parts = []
    for layout, start, end in spans:
        part = values[start:end]
        records = layout.record.unpack(b"".join(v[:r] for v in part), len(part))
        records.update(layout.images.decode_values([memoryview(v)[r:] for v in part]))
        parts.append(records)
    where = np.concatenate(inverse)
    return {k: np.concatenate([p[k] for p in parts])[where] for k in parts[0]}


class MixedSampler:
    """Minibatches with `demo_fraction` of rows from `demo` and the rest from `online`.

    When one buffer is empty every row comes from the other. Rows are ordered online first,
    then demo; both buffers must hold the same fields and share one Redis client (a draw reads
    both in the same round trips).
    """

    def __init__(self, online: ReplayBuffer, demo: ReplayBuffer, demo_fraction: float = 0.5) -> None:
        if not 0.0 <= demo_fraction <= 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1], got {demo_fraction}")
        if online._client is not demo._client:  # noqa: SLF001
            raise ValueError("the online and demo buffers of a MixedSampler must share one Redis client")
        self.online = online
        self.demo = demo
        self.demo_fraction = demo_fraction

    def split(self, n: int) -> tuple[int, int]:
        """(online rows, demo rows) of a minibatch of `n` when both buffers hold data."""
        n_demo = int(np.floor(n * self.demo_fraction + 0.5))
        return n - n_demo, n_demo

    def inserts(self) -> tuple[int, int]:
        """(online, demo) insert counters, in one round trip."""
        online, demo = self.online._client.mget(self.online._keys[0], self.demo._keys[0])  # noqa: SLF001
        return int(online or 0), int(demo or 0)

    def draw(self, n: int, rng: np.random.Generator) -> Draw:
        """A minibatch of `n` transitions mixed as described above, with the counters read with it."""
        names = f"both replay buffers ({self.online.name!r}, {self.demo.name!r}) are"
        batch, rows, inserts = _draw([self.online, self.demo], list(self.split(n)), rng, name=names)
        return Draw(batch, rows, inserts)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A minibatch of `n` transitions mixed as described above."""
        return self.draw(n, rng).batch


class PrefetchSampler:
    """The draws of `sampler.draw(n, rng)` called again and again, each made on a background thread
    while the caller works on the one before (an image draw is decode-bound, and OpenCV and the
    Redis socket release the GIL, so the next draw's decode overlaps the learner's update).

    `draw()` returns exactly what the serial loop would: the same generator stream, so the same
    rows of the same stored transitions. A draw sees the buffers as they were when it started,
    at the previous `draw()` call. A draw that fails (Redis unreachable) puts the generator back
    where it was before it, and the next `draw()` makes it again in the caller's thread, so a
    retried draw repeats the same rows. One draw runs at a time; while this object lives nothing
    else may use `rng` or draw from the sampler.
    """

    def __init__(self, sampler: MixedSampler, n: int, rng: np.random.Generator) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.sampler, self.n, self.rng = sampler, n, rng
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="replay-prefetch")
        self._pending: Future | None = None

    def _draw(self) -> Draw:
        start = self.rng.bit_generator.state
        try:
            return self.sampler.draw(self.n, self.rng)
        except BaseException:
            self.rng.bit_generator.state = start
            raise

    def draw(self) -> Draw:
        """This minibatch (drawn in the background since the last call, or now), and the next one started."""
        pending, self._pending = self._pending, None
        got = self._draw() if pending is None else pending.result()
        self._pending = self._pool.submit(self._draw)
        return got

    def close(self) -> None:
        """Wait for the draw in flight (its rows are dropped) and stop the thread."""
        self._pool.shutdown(wait=True)
        self._pending = None


__all__ = ["Draw", "MixedSampler", "PrefetchSampler", "ReplayBuffer", "ReplayMemory", "ReplayMemoryError"]
