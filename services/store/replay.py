"""Durable replay buffers in Redis for off-policy learning, and 50/50 online/demo mixing.

Layout of buffer N (all under `structrl:replay:N:`):
  slot:<i>      one transition packed with `pack_arrays`, i in [0, capacity)
  inserts       how many transitions were ever added; transition k goes to slot k % capacity
  schema        JSON {field: [dtype, shape]} fixed by the first add
  capacity      fixed by the first add, so a reopened buffer cannot index the ring differently
  ids, slot_ids hashes id -> slot and slot -> id for `add_idempotent`

Everything lives in Redis, so a learner restarted with the same client and name sees the same
data (how durable Redis itself is depends on its persistence settings, e.g. AOF). Each add is
one Lua script: the schema check, the counter and the slot writes happen atomically, and a
rejected add writes nothing. The script builds slot keys from a prefix, so it targets a
standalone (or replicated) Redis, not Redis Cluster.
"""

from __future__ import annotations

import json

import numpy as np
import redis

from services.store.keys import check_name, key
from services.store.serialize import pack_arrays, pack_rows, unpack_arrays
from structrl.wire import DTYPES

# KEYS: inserts, schema, ids, slot_ids, capacity. ARGV: capacity, schema JSON, slot key prefix,
# k (0, or one id per record), k ids, then the records. Returns {1, inserts, flag per record}
# (flag 0: that id was already ingested, nothing written for it), {-1, stored schema} or
# {-2, stored capacity}. A repeated id inside one call is written once.
_ADD_LUA = """
local cap = tonumber(ARGV[1])
local stored_cap = redis.call('GET', KEYS[5])
if stored_cap and tonumber(stored_cap) ~= cap then return {-2, stored_cap} end
local schema = redis.call('GET', KEYS[2])
if schema and schema ~= ARGV[2] then return {-1, schema} end
if not schema then redis.call('SET', KEYS[2], ARGV[2]) end
if not stored_cap then redis.call('SET', KEYS[5], cap) end
local k = tonumber(ARGV[4])
local first = 5 + k
local n = tonumber(redis.call('GET', KEYS[1]) or '0')
local out = {1, 0}
for i = first, #ARGV do
  local tid = nil
  if k > 0 then tid = ARGV[5 + i - first] end
  if tid and redis.call('HEXISTS', KEYS[3], tid) == 1 then
    out[#out + 1] = 0
  else
    n = redis.call('INCR', KEYS[1])
    local slot = (n - 1) % cap
    -- An overwritten slot forgets its id, which keeps the id index bounded by the capacity.
    local old = redis.call('HGET', KEYS[4], slot)
    if old then
      redis.call('HDEL', KEYS[3], old)
      redis.call('HDEL', KEYS[4], slot)
    end
    redis.call('SET', ARGV[3] .. slot, ARGV[i])
    if tid then
      redis.call('HSET', KEYS[3], tid, slot)
      redis.call('HSET', KEYS[4], slot, tid)
    end
    out[#out + 1] = 1
  end
end
out[2] = n
return out
"""

Schema = dict[str, tuple[str, tuple[int, ...]]]  # field -> (dtype name, per-transition shape)


def _schema_json(schema: Schema) -> str:
    # Canonical text: the Lua script compares schemas as strings.
    return json.dumps({k: [d, list(s)] for k, (d, s) in sorted(schema.items())}, separators=(",", ":"))


def _schema_from_json(text: bytes) -> Schema:
    return {k: (d, tuple(s)) for k, (d, s) in json.loads(text).items()}


def _describe_mismatch(got: Schema, want: Schema) -> str:
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or extra:
        return f"fields differ from the buffer's: missing {missing}, unexpected {extra}"
    for name in sorted(want):
        if got[name] != want[name]:
            (gd, gs), (wd, ws) = got[name], want[name]
            return f"field {name!r}: {gd}{list(gs)} per transition, buffer holds {wd}{list(ws)}"
    return "schema differs"


def _groups(records: list[bytes], *, max_bytes: int) -> list[list[bytes]]:
    groups: list[list[bytes]] = [[]]
    size = 0
    for r in records:
        if groups[-1] and size + len(r) > max_bytes:
            groups.append([])
            size = 0
        groups[-1].append(r)
        size += len(r)
    return groups


class ReplayBuffer:
    """A ring of `capacity` transitions in Redis, sampled uniformly. `client` returns bytes."""

    def __init__(self, client: redis.Redis, name: str, *, capacity: int, max_call_bytes: int = 64 << 20) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.name = check_name("buffer name", name)
        self.capacity = capacity
        self.max_call_bytes = max_call_bytes
        self._client = client
        self._add = client.register_script(_ADD_LUA)
        self._prefix = key("replay", name)
        self._keys = [f"{self._prefix}:{k}" for k in ("inserts", "schema", "ids", "slot_ids", "capacity")]
        stored = client.get(self._keys[4])
        if stored is not None and int(stored) != capacity:
            raise ValueError(f"replay buffer {name!r} was created with capacity {int(stored)}, not {capacity}")
        self._schema: Schema | None = None  # cached once known: it never changes after the first add

    def _slot_key(self, slot: int) -> str:
        return f"{self._prefix}:slot:{slot}"

    def _stored_schema(self) -> Schema | None:
        if self._schema is None:
            raw = self._client.get(self._keys[1])
            self._schema = None if raw is None else _schema_from_json(raw)
        return self._schema

    def _check(self, schema: Schema) -> None:
        stored = self._stored_schema()
        if stored is not None and stored != schema:
            self._schema = None  # the cache may predate a clear() by another process: re-read once
            stored = self._stored_schema()
        if stored is not None and stored != schema:
            raise ValueError(f"replay buffer {self.name!r}: {_describe_mismatch(schema, stored)}")

    def _write(self, schema: Schema, records: list[bytes], ids: list[str]) -> tuple[int, list[bool]]:
        """One atomic script call; returns (inserts afterwards, written flag per record)."""
        self._check(schema)
        text = _schema_json(schema)
        reply = self._add(
            keys=self._keys, args=[self.capacity, text, f"{self._prefix}:slot:", len(ids), *ids, *records]
        )
        status, value = reply[0], reply[1]
        if status == -1:  # another writer fixed a different schema first
            self._schema = _schema_from_json(value)
            raise ValueError(f"replay buffer {self.name!r}: {_describe_mismatch(schema, self._schema)}")
        if status == -2:
            raise ValueError(f"replay buffer {self.name!r} was created with capacity {int(value)}, not {self.capacity}")
        return int(value), [bool(f) for f in reply[2:]]

    def add(self, transitions: dict[str, np.ndarray]) -> int:
        """Append transitions (leading axis = transitions); return the insert counter afterwards.

        Every field must have the same leading length; the per-transition dtypes and shapes
        must match the buffer's (fixed by the first add). On any mismatch ValueError names the
        field and nothing is written.
        """
        arrays, n = self._batched(transitions)
        schema = self._schema_of(arrays, batched=True)
        if n == 0:
            self._check(schema)
            return self.inserts()
        return self._add_records(schema, arrays, n, None)[0]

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
        schema = self._schema_of(arrays, batched=True)
        if n == 0:
            self._check(schema)
            return []
        return self._add_records(schema, arrays, n, list(transition_ids))[1]

    def _add_records(
        self, schema: Schema, arrays: dict[str, np.ndarray], n: int, ids: list[str] | None
    ) -> tuple[int, list[bool]]:
        records = pack_rows(arrays)
        # Several script calls for a large batch keep each command well under Redis's query
        # buffer limit; every call carries the same, already validated schema.
        inserts, flags, start = 0, [], 0
        for group in _groups(records, max_bytes=self.max_call_bytes):
            group_ids = [] if ids is None else ids[start : start + len(group)]
            inserts, written = self._write(schema, group, group_ids)
            flags += written
            start += len(group)
        return inserts, flags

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
        schema = self._schema_of(arrays, batched=False)
        return self._write(schema, [pack_arrays(arrays)], [transition_id])[1][0]

    @staticmethod
    def _schema_of(arrays: dict[str, np.ndarray], *, batched: bool) -> Schema:
        schema: Schema = {}
        for k, a in arrays.items():
            if a.dtype.name not in DTYPES:
                raise ValueError(f"field {k!r}: dtype {a.dtype} is not supported (allowed: {', '.join(DTYPES)})")
            schema[k] = (a.dtype.name, tuple(a.shape[1:] if batched else a.shape))
        return schema

    def inserts(self) -> int:
        """How many transitions were ever added (including overwritten ones)."""
        return int(self._client.get(self._keys[0]) or 0)

    def size(self) -> int:
        """How many transitions are stored now: min(inserts, capacity)."""
        return min(self.inserts(), self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`n` transitions drawn uniformly with replacement from the stored slots, stacked [n, ...]."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        size = self.size()
        if size == 0:
            raise ValueError(f"replay buffer {self.name!r} is empty")
        idx = rng.integers(0, size, size=n)
        # Fetch and decode each distinct slot once; repeats are filled in by indexing.
        uniq, inverse = np.unique(idx, return_inverse=True)
        raws = self._client.mget([self._slot_key(int(i)) for i in uniq])
        records = []
        for slot, raw in zip(uniq, raws, strict=True):
            if raw is None:  # slots below size() are never deleted, so this means outside interference
                raise RuntimeError(f"replay buffer {self.name!r}: slot {slot} is missing")
            records.append(unpack_arrays(raw)[0])
        return {k: np.stack([r[k] for r in records])[inverse] for k in records[0]}

    def clear(self) -> None:
        """Delete every key of this buffer (its data, counter, schema and ids)."""
        slots = [self._slot_key(i) for i in range(self.size())]
        for start in range(0, len(slots), 1000):
            self._client.delete(*slots[start : start + 1000])
        self._client.delete(*self._keys)
        self._schema = None


class MixedSampler:
    """Minibatches with `demo_fraction` of rows from `demo` and the rest from `online`.

    When one buffer is empty every row comes from the other. Rows are ordered online first,
    then demo; both buffers must hold the same fields.
    """

    def __init__(self, online: ReplayBuffer, demo: ReplayBuffer, demo_fraction: float = 0.5) -> None:
        if not 0.0 <= demo_fraction <= 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1], got {demo_fraction}")
        self.online = online
        self.demo = demo
        self.demo_fraction = demo_fraction

    def split(self, n: int) -> tuple[int, int]:
        """(online rows, demo rows) for a minibatch of `n` given what the buffers hold now."""
        has_online, has_demo = self.online.size() > 0, self.demo.size() > 0
        if not (has_online or has_demo):
            raise ValueError(f"both replay buffers ({self.online.name!r}, {self.demo.name!r}) are empty")
        if not has_demo:
            return n, 0
        if not has_online:
            return 0, n
        n_demo = int(np.floor(n * self.demo_fraction + 0.5))
        return n - n_demo, n_demo

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A minibatch of `n` transitions mixed as described above."""
        n_online, n_demo = self.split(n)
        parts = [buf.sample(k, rng) for buf, k in ((self.online, n_online), (self.demo, n_demo)) if k > 0]
        if len(parts) == 1:
            return parts[0]
        online, demo = parts
        if set(online) != set(demo):
            raise ValueError(f"online and demo buffers hold different fields: {sorted(online)} vs {sorted(demo)}")
        for k in online:
            if online[k].shape[1:] != demo[k].shape[1:] or online[k].dtype != demo[k].dtype:
                raise ValueError(
                    f"field {k!r}: online {online[k].dtype}{list(online[k].shape[1:])} "
                    f"vs demo {demo[k].dtype}{list(demo[k].shape[1:])}"
                )
        return {k: np.concatenate([online[k], demo[k]]) for k in online}
