"""On-policy rollout queue: workers push version-tagged batches, the learner pops fresh ones.

A batch is named numpy arrays packed with `pack_arrays` (msgpack with raw buffers, never
pickled); the PPO run's batches are segments, `structrl.segment.Segment.to_arrays()` on the
worker and `Segment.from_arrays()` in the learner. The queue itself checks only the tags.

A Redis list per run (`structrl:run:R:rollouts:queue`): RPUSH by workers, BLPOP/LPOP by the learner,
so batches are consumed in arrival order and each is delivered once. A batch collected by a
policy older than `current_version - max_staleness` is dropped on pop and counted, so on-policy
losses never see data from a policy too far from the one being updated.

Frames (uint8 arrays [K, H, W, 3]: a VLA segment's `images/<camera>` and `final_images/<camera>`)
travel raw, or with `image_codec` as one lossless image file per array (the replay's
`ImageCodec`, Zstandard by default: `services.store.images.encode_frames`); the meta map's `frames` entry names
those arrays with their shapes and codec, and the learner's pop gives back the exact frames.
Only lossless codecs are taken: PPO scores each chunk under the frames the policy acted on, and a
lossy copy would move the ratio away from 1 before any update. A pop reads each batch's tags and
`frames` entry, drops the stale batches, and only then decodes the files of the fresh ones: a
stale batch costs no image decoding (so one whose files are corrupt is counted stale, and a fresh
one with corrupt files is dropped and counted malformed).

Delivery is at most once: batches popped by a learner that then crashes are lost, which is
acceptable for on-policy data (it would be stale after the restart anyway). Redis going away in
the middle of a pop keeps what was already taken (the counters are then best effort); a push
that a worker retries after a lost reply (services/store/retry.py) can arrive twice, which only
happens when the connection drops between Redis executing the RPUSH and its answer.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import redis

from services.store.images import ImageCodec, decode_frames, encode_frames
from services.store.keys import check_name, run_key
from services.store.retry import UNREACHABLE
from services.store.serialize import SerializationError, pack_arrays, unpack_arrays

# Reserved meta keys written by push(); the rest of the meta map is the caller's.
VERSION = "version"
WORKER_ID = "worker_id"
PUSHED_AT = "pushed_at"
FRAMES = "frames"  # {array name: {"shape": [K, H, W, 3], "codec": ImageCodec.describe()}}
_RESERVED = (VERSION, WORKER_ID, PUSHED_AT, FRAMES)


def is_frames(array: np.ndarray) -> bool:
    """uint8 RGB frames [K, H, W, 3] with at least one frame: what an image codec stores."""
    return array.dtype == np.uint8 and array.ndim == 4 and array.shape[-1] == 3 and array.shape[0] > 0


@dataclass
class RolloutBatch:
    """One pushed batch: its named arrays (a segment's, say), the collecting policy version,
    the worker that sent it, and any extra meta (including `pushed_at`, a Unix time)."""

    arrays: dict[str, np.ndarray]
    version: int
    worker_id: str
    meta: dict = field(default_factory=dict)


class RolloutQueue:
    """Rollout batches of one run, with a staleness bound enforced on pop."""

    def __init__(
        self, client: redis.Redis, run_id: str, *, max_staleness: int, image_codec: ImageCodec | None = None
    ) -> None:
        if max_staleness < 0:
            raise ValueError(f"max_staleness must be >= 0, got {max_staleness}")
        if image_codec is not None and not image_codec.lossless:
            raise ValueError(f"the rollout queue stores frames losslessly (png), not {image_codec.describe()}: PPO "
                             "scores each chunk under the frames the policy acted on")  # fmt: skip
        self.run_id = check_name("run_id", run_id)
        self.max_staleness = max_staleness
        self.image_codec = image_codec  # None: frames travel raw
        self._client = client
        self._queue = run_key(run_id, "rollouts", "queue")
        self._stale = run_key(run_id, "rollouts", "dropped_stale")
        self._malformed = run_key(run_id, "rollouts", "dropped_malformed")

    def push(self, batch: Mapping[str, np.ndarray], *, version: int, worker_id: str, meta: dict | None = None) -> None:
        """Append `batch` collected by policy `version` on `worker_id`."""
        if not batch:
            raise ValueError("batch must hold at least one array")
        if not isinstance(version, int) or isinstance(version, bool) or version < 0:
            raise ValueError(f"version must be a non-negative int, got {version!r}")
        if not isinstance(worker_id, str) or not worker_id:
            raise ValueError(f"worker_id must be a non-empty str, got {worker_id!r}")
        clash = sorted(set(meta or {}) & set(_RESERVED))
        if clash:
            raise ValueError(f"meta keys {clash} are reserved by the rollout queue")
        full_meta = {**(meta or {}), VERSION: version, WORKER_ID: worker_id, PUSHED_AT: time.time()}
        arrays = dict(batch)
        if self.image_codec is not None:
            codec, frames = self.image_codec, {}
            for name, a in batch.items():
                a = np.asarray(a)
                if is_frames(a):
                    arrays[name] = np.frombuffer(encode_frames(codec, a), np.uint8)
                    frames[name] = {"shape": list(a.shape), "codec": codec.describe()}
            if frames:
                full_meta[FRAMES] = frames
        self._client.rpush(self._queue, pack_arrays(arrays, full_meta))

    def pop(self, *, current_version: int, max_items: int, timeout: float) -> list[RolloutBatch]:
        """Up to `max_items` fresh batches, oldest first, waiting up to `timeout` s for the first.

        Stale batches (version < current_version - max_staleness) are dropped and counted in
        `dropped_stale()`; the wait continues until a fresh batch arrives or the time is up, so
        an empty list means nothing fresh came within `timeout`. timeout <= 0 never blocks.
        """
        if max_items < 1:
            raise ValueError(f"max_items must be >= 1, got {max_items}")
        oldest_ok = current_version - self.max_staleness
        deadline = time.monotonic() + max(timeout, 0.0)
        while True:
            raw = self._take(max_items, deadline)
            unpacked = self._unpack(raw)
            kept = [(b, frames) for b, frames in unpacked if b.version >= oldest_ok]
            n_stale = len(unpacked) - len(kept)
            fresh = self._decode_frames(kept)  # after the filter: a stale batch's files are never decoded
            if n_stale:
                with contextlib.suppress(*UNREACHABLE):  # the fresh batches matter more than the count
                    self._client.incrby(self._stale, n_stale)
            # After dropping only stale items, look again even past the deadline: fresh batches
            # may wait behind them, and the queue drains, so this ends.
            if fresh or (not raw and time.monotonic() >= deadline):
                return fresh

    def _take(self, max_items: int, deadline: float) -> list[bytes]:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return self._client.lpop(self._queue, max_items) or []
        # BLPOP waits for the first item (0 would mean forever, hence the floor), LPOP takes the rest.
        first = self._client.blpop([self._queue], timeout=max(remaining, 0.01))
        if first is None:
            return []
        rest = None
        if max_items > 1:
            with contextlib.suppress(*UNREACHABLE):  # the first batch is taken: return it regardless
                rest = self._client.lpop(self._queue, max_items - 1)
        return [first[1], *(rest or [])]

    def _unpack(self, raw: list[bytes]) -> list[tuple[RolloutBatch, list[_EncodedFrames]]]:
        """Each well-formed item as a batch whose frames arrays still hold their image files, with
        the `frames` entry read; the others are counted malformed."""
        out = []
        n_malformed = 0
        for item in raw:
            try:
                arrays, meta = unpack_arrays(item)
                version, worker_id = meta.pop(VERSION), meta.pop(WORKER_ID)
                if not isinstance(version, int) or not isinstance(worker_id, str):
                    raise SerializationError(f"bad version {version!r} or worker_id {worker_id!r}")
                frames = _frames_entry(arrays, meta.pop(FRAMES, {}))
            except (SerializationError, KeyError):
                # One bad producer must not stop the learner: count it where monitoring can see it.
                n_malformed += 1
                continue
            out.append((RolloutBatch(arrays=arrays, version=version, worker_id=worker_id, meta=meta), frames))
        self._count_malformed(n_malformed)
        return out

    def _decode_frames(self, unpacked: list[tuple[RolloutBatch, list[_EncodedFrames]]]) -> list[RolloutBatch]:
        """The batches with their frames decoded (in place); one whose files do not decode is
        dropped and counted malformed."""
        out: list[RolloutBatch] = []
        n_malformed = 0
        for batch, frames in unpacked:
            try:
                for f in frames:
                    batch.arrays[f.name] = decode_frames(f.codec, batch.arrays[f.name].tobytes(), f.shape, f.name)
            except SerializationError:
                n_malformed += 1
                continue
            out.append(batch)
        self._count_malformed(n_malformed)
        return out

    def _count_malformed(self, n: int) -> None:
        if n:
            with contextlib.suppress(*UNREACHABLE):
                self._client.incrby(self._malformed, n)

    def depth(self) -> int:
        """Batches waiting in the queue (stale ones included until popped)."""
        return int(self._client.llen(self._queue))

    def dropped_stale(self) -> int:
        """Batches dropped on pop for exceeding the staleness bound, since the queue was created."""
        return int(self._client.get(self._stale) or 0)

    def dropped_malformed(self) -> int:
        """Batches dropped on pop because they could not be decoded."""
        return int(self._client.get(self._malformed) or 0)

    def clear(self) -> None:
        """Drop all waiting batches (e.g. when a learner restarts from a checkpoint)."""
        self._client.delete(self._queue)


@dataclass(frozen=True)
class _EncodedFrames:
    """A frames array of a popped batch, still one image file (uint8 bytes [L]) until decoded."""

    name: str
    codec: ImageCodec
    shape: tuple[int, ...]  # [K, H, W, 3]


def _frames_entry(arrays: dict[str, np.ndarray], frames: object) -> list[_EncodedFrames]:
    """The arrays the meta's `frames` entry names, with their codecs and shapes; SerializationError
    naming the field on anything that is not such an entry. Reads no image file."""
    if not isinstance(frames, dict):
        raise SerializationError(f"meta {FRAMES!r} must be a map, got {type(frames).__name__}")
    out = []
    for name, entry in frames.items():
        if name not in arrays:
            raise SerializationError(f"meta {FRAMES!r} names field {name!r}, which the batch lacks")
        shape, codec = (entry.get("shape"), entry.get("codec")) if isinstance(entry, dict) else (None, None)
        if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
            raise SerializationError(f"field {name!r}: meta {FRAMES!r} shape must be a list of ints, got {shape!r}")
        try:
            image_codec = ImageCodec.parse(codec)
        except (TypeError, ValueError, IndexError):
            raise SerializationError(f"field {name!r}: {codec!r} is not an image codec") from None
        stored = arrays[name]
        if stored.dtype != np.uint8 or stored.ndim != 1:
            raise SerializationError(f"field {name!r}: an encoded image must be uint8 bytes [L]")
        out.append(_EncodedFrames(name, image_codec, tuple(shape)))
    return out
