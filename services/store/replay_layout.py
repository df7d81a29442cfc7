"""The replay ring's storage in Redis: the key layout, the add script, a buffer's stored schema and
a sampler's copy of the record blocks (services/store/replay.py is the interface over them).

Layout of buffer N (all under `structrl:replay:N:`):
  block:<b>     records of slots [b * block_slots, (b + 1) * block_slots), allocated whole on first use
  slot:<i>      record + images of slot i (schemas with image fields, instead of blocks)
  inserts       how many transitions were ever added; transition k goes to slot k % capacity
  schema        JSON {format, capacity, block_slots, fields {name: [dtype, shape]},
                images {name: [shape, codec]}}, fixed by the first add
  capacity      fixed by the first add, so a reopened buffer cannot index the ring differently
  ids, slot_ids hashes id -> slot and slot -> id for idempotent adds
  value_bytes   bytes held in slot:* values
A record is a `RecordLayout` row: every field at a fixed offset, little-endian. Blocks are at most
`BLOCK_BYTES` (a power of two of slots), so a block read or write is one SETRANGE / GETRANGE of
contiguous bytes whatever the number of transitions in it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from services.store.images import ImageCodec, ImageCoder
from services.store.serialize import RecordLayout, Schema

LAYOUT_FORMAT = 2
BLOCK_BYTES = 1 << 20  # a block is at most this many bytes of records (a power of two of slots)

# KEYS: inserts, schema, ids, slot_ids, capacity, value_bytes. ARGV: capacity, schema JSON, key
# prefix, k (0, or one id per record), m records, record bytes R, block slots B, values (0: the
# records go to blocks, 1: one slot value per record), the records (m * R bytes; empty with
# values), k ids, then (values) one value per record. Returns {1, inserts, flags} with a '1' per
# record written and a '0' per id already ingested (nothing written for it); {-1, stored
# schema} or {-2, stored capacity}; an OOM error when the write would cross maxmemory. A
# repeated id inside one call is written once.
ADD_LUA = """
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
  -- one SETRANGE per run of consecutive slots inside a block, its bytes cut from the blob once per
  -- stretch of consecutive input rows (the whole blob when nothing was a duplicate). Lua builds
  -- large strings slowly (string.rep, table.concat), so a new block is allocated by Redis: a
  -- SETRANGE at its last byte creates it zeroed at its exact length.
  local function put(blk, off, a, b)
    local bk = prefix .. 'block:' .. blk
    if redis.call('EXISTS', bk) == 0 then redis.call('SETRANGE', bk, block_bytes(blk) - 1, '\0') end
    local piece = blob
    if a ~= 1 or b ~= m then piece = string.sub(blob, (a - 1) * R + 1, b * R) end
    redis.call('SETRANGE', bk, off * R, piece)
  end
  local run_blk, run_off, seg_a, seg_b, prev = nil, nil, nil, nil, nil
  for j = first, count do
    local i, s = new[j], slot_of(j)
    local blk = math.floor(s / B)
    if blk == run_blk and s == prev + 1 and i == seg_b + 1 then
      seg_b = i
    else
      if run_blk ~= nil then put(run_blk, run_off, seg_a, seg_b) end
      run_blk, run_off, seg_a, seg_b = blk, s - blk * B, i, i
    end
    prev = s
  end
  put(run_blk, run_off, seg_a, seg_b)
end
redis.call('SET', KEYS[1], n0 + count)
return {1, n0 + count, table.concat(flags)}
"""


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


def describe_mismatch(got: Schema, want: Schema) -> str:
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or extra:
        return f"fields differ from the buffer's: missing {missing}, unexpected {extra}"
    for name in sorted(want):
        if got[name] != want[name]:
            (gd, gs), (wd, ws) = got[name], want[name]
            return f"field {name!r}: {gd}{list(gs)} per transition, buffer holds {wd}{list(ws)}"
    return "schema differs"


class Layout:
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
    def parse(cls, text: bytes, name: str, *, threads: int) -> Layout:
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

    def mismatch(self, stored: Layout) -> str:
        if self.fields != stored.fields:
            return describe_mismatch(self.fields, stored.fields)
        for k in sorted(stored.codecs):
            if self.codecs[k] != stored.codecs[k]:
                return f"field {k!r}: this writer encodes {self.codecs[k].describe()}, the buffer holds " \
                       f"{stored.codecs[k].describe()}"  # fmt: skip
        return "schema differs"


class Mirror:
    """A sampler's copy of a buffer's record blocks, up to `synced` inserts.

    The copy is allocated zeroed for the whole capacity (the OS maps its pages on first write, so
    an empty buffer costs nothing) and filled from the blocks: after `sync`, slot s holds the
    record Redis held there when it was read, or a newer one (a writer that laps the ring between
    the counter read and the block read); a later sync reads such a slot again.
    """

    def __init__(self, layout: Layout) -> None:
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
