"""Durable replay buffers in Redis for off-policy learning, and 50/50 online/demo mixing.

A buffer is a ring of `capacity` transitions in fixed-size binary records (`RecordLayout`:
every field at a fixed offset). Without camera images the records sit `block_slots` to a Redis
string, so a write of n transitions is a few SETRANGEs and no key or decode exists per
transition; a transition with images (`obs_images/<camera>`, services/store/images.py) is one
value per slot, its record followed by its encoded images.

Layout of buffer N (all under `structrl:replay:N:`):
  block:<b>     records of slots [b * block_slots, (b + 1) * block_slots), allocated whole on first use
  slot:<i>      record + images of slot i (schemas with image fields, instead of blocks)
  inserts       how many transitions were ever added; transition k goes to slot k % capacity
  schema        JSON {format, capacity, block_slots, fields {name: [dtype, shape]},
                images {name: [shape, codec]}}, fixed by the first add
  capacity      fixed by the first add, so a reopened buffer cannot index the ring differently
  ids, slot_ids hashes id -> slot and slot -> id for idempotent adds
  value_bytes   bytes held in slot:* values

Each add is one Lua script call: the schema and capacity checks, the memory-budget check, the id
lookups and all writes happen atomically, and a rejected add writes nothing.

A draw reads both buffers' counters and schemas in one MGET and picks slot floor(u * size) for
uniform u in [0, 1) from the caller's generator, with the sizes of that read. Records come from
the sampler's copy of the blocks (`_Mirror`), which the same draw brings up to date with one
GETRANGE per block of the transitions added since the last draw (sequential reads, no per-row
command), so a draw is one round trip plus one when the buffers grew, and the rows are gathered
by numpy from the copy. Redis stays the only durable state: a restarted sampler reads the
blocks again. Buffers with images are drawn with one MGET of the chosen slots' values (record
and images together, so the two always belong to one transition). A draw repeated with the
same generator state and the same stored transitions returns the same rows.

Memory: a write that would take Redis past its `maxmemory` (used_memory + what the write adds:
new blocks, values, ids) is refused with an `OOM` error before anything is written and raises
`ReplayMemoryError`; Redis counts it in `errorstat_OOM` (services/store/memory.py).

How durable the data is depends on Redis's persistence (AOF): the scripts replicate as their
effects, so the AOF holds plain SETRANGE / SET / HSET commands. The scripts build keys from a
prefix, so they target a standalone (or replicated) Redis, not Redis Cluster.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import redis
import redis.exceptions

from services.store.images import ImageCodec, ImageCoder, image_camera
from services.store.keys import check_name, key
from services.store.serialize import RecordLayout, Schema
from structrl.wire import DTYPES

LAYOUT_FORMAT = 2
BLOCK_BYTES = 1 << 20  # a block is at most this many bytes of records (a power of two of slots)

# KEYS: inserts, schema, ids, slot_ids, capacity, value_bytes. ARGV: capacity, schema JSON, key
# prefix, k (0, or one id per record), m records, record bytes R, block slots B, values (0: the
# records go to blocks, 1: one slot value per record), the records (m * R bytes; empty with
# values), k ids, then (values) one value per record. Returns {1, inserts, flags} with a '1' per
# record written and a '0' per id already ingested (nothing written for it); {-1, stored
# schema} or {-2, stored capacity}; an OOM error when the write would cross maxmemory. A
# repeated id inside one call is written once.
_ADD_LUA = """
local cap = tonumber(ARGV[1])
local stored_cap = redis.call('GET', KEYS[5])
if stored_cap and tonumber(stored_cap) ~= cap then return {-2, stored_cap} end
local schema = redis.call('GET', KEYS[2])
if schema and schema ~= ARGV[2] then return {-1, schema} end
local prefix, k, m = ARGV[3], tonumber(ARGV[4]), tonumber(ARGV[5])
local R, B, values = tonumber(ARGV[6]), tonumber(ARGV[7]), ARGV[8] == '1'
local blob, id0, val0 = ARGV[9], 9, 9 + k
local L = 4000  -- arguments per variadic command: Lua's unpack has a C-stack limit
local n0 = tonumber(redis.call('GET', KEYS[1]) or '0')
local exist = {}
for a = 1, k, L do
  local b = math.min(k, a + L - 1)
  local got = redis.call('HMGET', KEYS[3], unpack(ARGV, id0 + a, id0 + b))
  for j = 1, #got do exist[a + j - 1] = got[j] end
end
-- the ids of the slots this call may overwrite, as they are before it
local before = {}
if redis.call('HLEN', KEYS[4]) > 0 then
  local span = math.min(m, cap)
  for a = 0, span - 1, L do
    local ask = {}
    for s = a, math.min(span - 1, a + L - 1) do ask[#ask + 1] = (n0 + s) % cap end
    local got = redis.call('HMGET', KEYS[4], unpack(ask))
    for j = 1, #ask do before[ask[j]] = got[j] end
  end
end
-- record by record, as if one at a time: an id is known while its transition is stored, and a
-- slot overwritten earlier in this call forgets its id before a later record asks for it
local flags, new, seen, forgotten, holder = {}, {}, {}, {}, {}
local n = n0
for i = 1, m do
  local tid = nil
  if k > 0 then tid = ARGV[id0 + i] end
  local known = false
  if tid then
    if seen[tid] ~= nil then known = holder[seen[tid]] == tid
    else known = exist[i] and not forgotten[tid] end
  end
  if known then
    flags[i] = '0'
  else
    local s = n % cap
    if holder[s] == nil and before[s] then forgotten[before[s]] = true end
    holder[s] = tid or false
    if tid then seen[tid] = s end
    n = n + 1
    new[#new + 1] = i
    flags[i] = '1'
  end
end
local count = #new
if count == 0 then return {1, n0, table.concat(flags)} end
-- only the last `cap` new records survive this call; earlier ones would be overwritten in it
local first = math.max(1, count - cap + 1)
local function slot_of(j) return (n0 + j - 1) % cap end
local function block_bytes(blk) return math.min(B, cap - blk * B) * R end
-- what the write adds to Redis: the blocks it allocates, slot values, two index entries per id
local need, touched = 0, {}
for j = first, count do
  if values then
    need = need + #ARGV[val0 + new[j]] + 80
  else
    touched[math.floor(slot_of(j) / B)] = true
  end
  if k > 0 then need = need + 2 * (#ARGV[id0 + new[j]] + 64) end
end
for blk, _ in pairs(touched) do
  if redis.call('EXISTS', prefix .. 'block:' .. blk) == 0 then need = need + block_bytes(blk) end
end
local info = redis.call('INFO', 'memory')
local maxmem = tonumber(string.match(info, 'maxmemory:(%d+)'))
if maxmem > 0 then
  local used = tonumber(string.match(info, 'used_memory:(%d+)'))
  if used + need > maxmem then
    return redis.error_reply(string.format(
      'OOM replay write of %d transitions refused: used_memory %d + %d bytes > maxmemory %d',
      count - first + 1, used, need, maxmem))
  end
end
if not schema then redis.call('SET', KEYS[2], ARGV[2]) end
if not stored_cap then redis.call('SET', KEYS[5], cap) end
-- forget the ids of the slots overwritten now, which keeps the id index within the capacity
local dead = {}
for tid, _ in pairs(forgotten) do dead[#dead + 1] = tid end
for a = 1, #dead, L do redis.call('HDEL', KEYS[3], unpack(dead, a, math.min(#dead, a + L - 1))) end
if k == 0 then
  local slots = {}
  for j = first, count do if before[slot_of(j)] then slots[#slots + 1] = slot_of(j) end end
  for a = 1, #slots, L do redis.call('HDEL', KEYS[4], unpack(slots, a, math.min(#slots, a + L - 1))) end
else
  local by_id, by_slot = {}, {}
  local function flush_ids()
    if #by_id > 0 then
      redis.call('HSET', KEYS[3], unpack(by_id))
      redis.call('HSET', KEYS[4], unpack(by_slot))
      by_id, by_slot = {}, {}
    end
  end
  for j = first, count do
    local tid, s = ARGV[id0 + new[j]], slot_of(j)
    by_id[#by_id + 1] = tid
    by_id[#by_id + 1] = s
    by_slot[#by_slot + 1] = s
    by_slot[#by_slot + 1] = tid
    if #by_id >= L then flush_ids() end
  end
  flush_ids()
end
if values then
  local delta = 0
  for j = first, count do
    local vk = prefix .. 'slot:' .. slot_of(j)
    local v = ARGV[val0 + new[j]]
    delta = delta + #v - redis.call('STRLEN', vk)
    redis.call('SET', vk, v)
  end
  redis.call('INCRBY', KEYS[6], delta)
else
  -- one SETRANGE per run of consecutive slots inside a block; consecutive input rows of a run
  -- are cut from the blob in one piece
  local run_blk, run_off, pieces, seg_a, seg_b, prev = nil, nil, {}, nil, nil, nil
  local function flush_run()
    if run_blk == nil then return end
    pieces[#pieces + 1] = string.sub(blob, (seg_a - 1) * R + 1, seg_b * R)
    local bk = prefix .. 'block:' .. run_blk
    if redis.call('EXISTS', bk) == 0 then redis.call('SET', bk, string.rep('\\0', block_bytes(run_blk))) end
    redis.call('SETRANGE', bk, run_off * R, table.concat(pieces))
    run_blk, pieces = nil, {}
  end
  for j = first, count do
    local i, s = new[j], slot_of(j)
    local blk = math.floor(s / B)
    if blk ~= run_blk or s ~= prev + 1 then
      flush_run()
      run_blk, run_off, seg_a, seg_b = blk, s - blk * B, i, i
    elseif i == seg_b + 1 then
      seg_b = i
    else
      pieces[#pieces + 1] = string.sub(blob, (seg_a - 1) * R + 1, seg_b * R)
      seg_a, seg_b = i, i
    end
    prev = s
  end
  flush_run()
end
redis.call('SET', KEYS[1], n0 + count)
return {1, n0 + count, table.concat(flags)}
"""


class ReplayMemoryError(redis.exceptions.OutOfMemoryError):
    """A replay write refused because Redis would pass its `maxmemory`: nothing of it was written."""


@dataclass(frozen=True)
class ReplayMemory:
    """What a buffer holds and would hold full, in transitions and bytes."""

    capacity: int
    size: int
    record_bytes: int  # bytes of one transition's record (its images are stored beside it)
    block_bytes: int  # record blocks allocated so far (schemas without images)
    value_bytes: int  # slot values stored now: record + encoded images (schemas with images)
    index_bytes: int  # the id index (Redis's MEMORY USAGE estimate of both hashes)

    @property
    def bytes_used(self) -> int:
        return self.block_bytes + self.value_bytes + self.index_bytes

    @property
    def bytes_per_transition(self) -> float:
        """Mean bytes per stored transition (records, images, index); 0 when empty."""
        return self.bytes_used / self.size if self.size else 0.0

    @property
    def bytes_at_capacity(self) -> int:
        """The buffer's bytes once full: every block, and slot values and index at their mean so far."""
        per = (self.value_bytes + self.index_bytes) / self.size if self.size else 0.0
        blocks = self.record_bytes if self.value_bytes == 0 else 0
        return int(self.capacity * (blocks + per))


def _describe_mismatch(got: Schema, want: Schema) -> str:
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or extra:
        return f"fields differ from the buffer's: missing {missing}, unexpected {extra}"
    for name in sorted(want):
        if got[name] != want[name]:
            (gd, gs), (wd, ws) = got[name], want[name]
            return f"field {name!r}: {gd}{list(gs)} per transition, buffer holds {wd}{list(ws)}"
    return "schema differs"


class _Layout:
    """A buffer's schema as stored: the fields, the image codecs, the ring's blocks; and the
    record packing and image coding built from it."""

    def __init__(self, fields: Schema, codecs: Mapping[str, ImageCodec], capacity: int, *, threads: int) -> None:
        self.fields = dict(fields)  # every field, images included, as (dtype, per-transition shape)
        self.codecs = dict(codecs)  # image field -> codec
        self.capacity = capacity
        self.record = RecordLayout({k: v for k, v in self.fields.items() if k not in self.codecs})
        slots = 1 << max(0, (BLOCK_BYTES // self.record.record_bytes).bit_length() - 1)
        self.block_slots = min(slots, capacity)
        self.images = (ImageCoder({k: (self.fields[k][1], c) for k, c in self.codecs.items()}, threads=threads)
                       if self.codecs else None)  # fmt: skip
        # canonical: the add script compares schemas as strings
        images = {k: [list(self.fields[k][1]), c.describe()] for k, c in sorted(self.codecs.items())}
        obj = {"format": LAYOUT_FORMAT, "capacity": capacity, "block_slots": self.block_slots, "images": images,
               "fields": {k: [d, list(s)] for k, (d, s) in sorted(self.fields.items()) if k not in self.codecs}}
        self.text = json.dumps(obj, separators=(",", ":"), sort_keys=True).encode()

    @classmethod
    def parse(cls, text: bytes, name: str, *, threads: int) -> _Layout:
        obj = json.loads(text)
        if not isinstance(obj, dict) or obj.get("format") != LAYOUT_FORMAT:
            raise ValueError(f"replay buffer {name!r} was written in an older layout (one record per key); "
                             "clear it (ReplayBuffer.clear) or use another name")  # fmt: skip
        fields: Schema = {k: (d, tuple(s)) for k, (d, s) in obj["fields"].items()}
        codecs = {}
        for k, (shape, codec) in obj["images"].items():
            fields[k] = ("uint8", tuple(shape))
            codecs[k] = ImageCodec.parse(codec)
        layout = cls(fields, codecs, int(obj["capacity"]), threads=threads)
        if layout.text != text:  # e.g. blocks sized by another rule: never read them with this one
            raise ValueError(f"replay buffer {name!r}: stored schema {text[:200]!r} is not in this version's layout")
        return layout

    def mismatch(self, stored: _Layout) -> str:
        if self.fields != stored.fields:
            return _describe_mismatch(self.fields, stored.fields)
        for k in sorted(stored.codecs):
            if self.codecs[k] != stored.codecs[k]:
                return f"field {k!r}: this writer encodes {self.codecs[k].describe()}, the buffer holds " \
                       f"{stored.codecs[k].describe()}"  # fmt: skip
        return "schema differs"


class _Mirror:
    """A sampler's copy of a buffer's record blocks, up to `synced` inserts.

    The copy is allocated zeroed for the whole capacity (the OS maps its pages on first write, so
    an empty buffer costs nothing) and filled from the blocks: after `sync`, slot s holds the
    record Redis held there when it was read, or a newer one (a writer that laps the ring between
    the counter read and the block read); a later sync reads such a slot again.
    """

    def __init__(self, layout: _Layout) -> None:
        self.layout = layout
        self.data = np.zeros(layout.capacity * layout.record.record_bytes, np.uint8)
        self.rows = self.data.view(layout.record.dtype)
        self.synced = 0

    def ranges(self, inserts: int) -> list[tuple[int, int, int]]:
        """(block, first slot, end slot) of every slot written since the last sync."""
        cap, b = self.layout.capacity, self.layout.block_slots
        if inserts < self.synced:  # cleared and refilled by another process: read everything again
            self.synced = 0
        new = inserts - self.synced
        if new <= 0:
            return []
        first, count = (0, cap) if new >= cap else (self.synced % cap, new)
        out = []
        s = first
        while count > 0:
            blk = s // b
            end = min(s + count, (blk + 1) * b, cap)
            out.append((blk, s, end))
            count -= end - s
            s = end % cap
        return out


class ReplayBuffer:
    """A ring of `capacity` transitions in Redis, sampled uniformly. `client` returns bytes.

    `image_codecs` names the codec per camera for writers (PNG for a camera not named);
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
        self._add = client.register_script(_ADD_LUA)
        self._prefix = key("replay", name)
        names = ("inserts", "schema", "ids", "slot_ids", "capacity", "value_bytes")
        self._keys = [f"{self._prefix}:{k}" for k in names]
        stored = client.get(self._keys[4])
        if stored is not None and int(stored) != capacity:
            raise ValueError(f"replay buffer {name!r} was created with capacity {int(stored)}, not {capacity}")
        self._stored_layout: _Layout | None = None  # the stored schema's, once read
        self._mirror: _Mirror | None = None
        self._writers: dict[tuple, _Layout] = {}  # layouts of what this object writes, by schema

    # -- schema -----------------------------------------------------------------------------
    def _observe(self, text: bytes | None) -> _Layout | None:
        """The layout of the stored schema `text` (None: no schema, an empty buffer), kept while
        the text stays the same; a changed text (a clear() and a new first add elsewhere) starts over."""
        current = self._stored_layout
        if text is None:
            self._stored_layout = self._mirror = None
        elif current is None or current.text != text:
            layout = _Layout.parse(text, self.name, threads=self.decode_threads)
            if layout.capacity != self.capacity:
                raise ValueError(f"replay buffer {self.name!r} was created with capacity {layout.capacity}, "
                                 f"not {self.capacity}")  # fmt: skip
            self._stored_layout, self._mirror = layout, None
        return self._stored_layout

    def _check(self, layout: _Layout) -> None:
        stored = self._stored_layout
        if stored is None or stored.text != layout.text:  # unknown yet, or a clear() by another process
            stored = self._observe(self._client.get(self._keys[1]))
        if stored is not None and stored.text != layout.text:
            raise ValueError(f"replay buffer {self.name!r}: {layout.mismatch(stored)}")

    def _layout_of(self, arrays: dict[str, np.ndarray], *, batched: bool) -> _Layout:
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
            codecs = {k: self.image_codecs.get(image_camera(k), ImageCodec()) for k in schema if image_camera(k)}
            self._writers[cache_key] = _Layout(schema, codecs, self.capacity, threads=self.decode_threads)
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
        self, layout: _Layout, arrays: dict[str, np.ndarray], n: int, ids: list[str] | None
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

    def _write(self, layout: _Layout, args: list) -> tuple[int, list[bool]]:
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
        return _gather([self], [0], inserts, [slots], layouts[0])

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
        if (layouts[i].fields, layouts[i].codecs) != (layout.fields, layout.codecs):  # capacities may differ
            pair = f"{buffers[used[0]].name!r} vs {buffers[i].name!r}"
            raise ValueError(f"online and demo buffers hold different fields ({pair}): "
                             f"{_describe_mismatch(layouts[i].fields, layout.fields)}")  # fmt: skip
    u = rng.random(total)
    slots, start = [], 0
    for i, k in enumerate(rows):
        slots.append(np.minimum((u[start : start + k] * sizes[i]).astype(np.int64), sizes[i] - 1))
        start += k
    return _gather(buffers, used, inserts, slots, layout), tuple(rows), tuple(inserts)


def _read_state(buffers: list[ReplayBuffer]) -> tuple[list[int], list[_Layout | None], list[int]]:
    """(inserts, stored layouts, sizes) of the buffers, in one MGET."""
    raw = buffers[0]._client.mget([k for b in buffers for k in (b._keys[0], b._keys[1])])  # noqa: SLF001
    inserts = [int(raw[2 * i] or 0) for i in range(len(buffers))]
    layouts = [b._observe(raw[2 * i + 1]) for i, b in enumerate(buffers)]  # noqa: SLF001
    sizes = [min(i, b.capacity) if lay is not None else 0 for i, b, lay in zip(inserts, buffers, layouts, strict=True)]
    return inserts, layouts, sizes


def _gather(buffers: list[ReplayBuffer], used: list[int], inserts: list[int], slots: list, layout: _Layout) -> dict:
    """The rows at `slots[i]` of each used buffer i, in that order, as one batch."""
    if layout.images is None:
        return layout.record.columns(np.concatenate(_mirror_rows(buffers, used, inserts, slots)))
    return _value_rows(buffers, used, slots, layout)


def _mirror_rows(buffers: list[ReplayBuffer], used: list[int], inserts: list[int], slots: list[np.ndarray]) -> list:
    """The records at `slots` of each used buffer, from its mirror, synced first (one pipeline)."""
    plans = []
    pipe = buffers[0]._client.pipeline(transaction=False)  # noqa: SLF001
    for i in used:
        buf = buffers[i]
        if buf._mirror is None:  # noqa: SLF001
            buf._mirror = _Mirror(buf._stored_layout)  # noqa: SLF001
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


def _value_rows(buffers: list[ReplayBuffer], used: list[int], slots: list[np.ndarray], layout: _Layout) -> dict:
    """The transitions at `slots` of buffers with images: one MGET of the distinct slots' values,
    each decoded once however often it was drawn."""
    keys, inverse, offset = [], [], 0
    for i in used:
        distinct, where = np.unique(slots[i], return_inverse=True)
        keys += [f"{buffers[i]._prefix}:slot:{s}" for s in distinct.tolist()]  # noqa: SLF001
        inverse.append(where + offset)
        offset += len(distinct)
    values = buffers[0]._client.mget(keys)  # noqa: SLF001
    r = layout.record.record_bytes
    for k, v in zip(keys, values, strict=True):
        if v is None or len(v) < r:
            raise RuntimeError(f"replay: {k} is missing")
    records = layout.record.unpack(b"".join(v[:r] for v in values), len(values))
    records.update(layout.images.decode_values([memoryview(v)[r:] for v in values]))
    where = np.concatenate(inverse)
    return {k: v[where] for k, v in records.items()}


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


__all__ = ["Draw", "MixedSampler", "ReplayBuffer", "ReplayMemory", "ReplayMemoryError"]
