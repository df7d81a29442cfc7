"""Versioned policy weights in Redis: chunked safetensors blobs, a checksum, a `latest` pointer.

Layout for run R (all under `structrl:run:R:weights:`):
  blob:<blob_id>:<i>    chunk i of a safetensors blob (Redis values cap at 512 MB)
  version:<v>           hash: version, blob_id, sha256, n_chunks, size, chunk_bytes, config (JSON), created
  versions              sorted set of committed versions
  latest                the newest committed version
  pinned                set of versions `prune` keeps whatever their age (queued evaluations)
  published             pub/sub channel; the message is the version number

A publish first uploads the chunks under a fresh blob id with a TTL, then one Lua script checks
that every chunk exists, removes the TTLs, writes the version hash, moves `latest` and
publishes, atomically and only forward. A publisher that dies mid-upload therefore never moves
`latest`, and its orphaned chunks expire on their own.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
import uuid
from dataclasses import dataclass

import redis
import torch

from services.store.keys import check_name, run_key
from services.store.serialize import SerializationError, pack_tensors, unpack_tensors

DEFAULT_CHUNK_BYTES = 32 * 1024 * 1024
MAX_CHUNK_BYTES = 512 * 1024 * 1024

# KEYS: latest, versions, version hash, chunk keys...; ARGV: version, channel, then hash field/value pairs.
# Returns {1, version} on success, {0, latest} if the version is not newer, {-1, i} if chunk i is gone.
_COMMIT_LUA = """
local version = tonumber(ARGV[1])
local latest = tonumber(redis.call('GET', KEYS[1]) or '-1')
if version <= latest then return {0, latest} end
for i = 4, #KEYS do
  if redis.call('EXISTS', KEYS[i]) == 0 then return {-1, i - 4} end
end
for i = 4, #KEYS do redis.call('PERSIST', KEYS[i]) end
redis.call('HSET', KEYS[3], unpack(ARGV, 3))
redis.call('ZADD', KEYS[2], version, version)
redis.call('SET', KEYS[1], version)
redis.call('PUBLISH', ARGV[2], version)
return {1, version}
"""


class WeightStoreError(RuntimeError):
    """A version is missing, incomplete, corrupt (checksum mismatch) or not newer than `latest`."""


@dataclass(frozen=True)
class WeightInfo:
    """The metadata of one committed version (no tensors)."""

    version: int
    sha256: str
    size: int
    n_chunks: int
    config: dict
    created: float
    blob_id: str


class WeightStore:
    """Versioned weights of one run. `client` must return bytes (decode_responses=False)."""

    def __init__(
        self,
        client: redis.Redis,
        run_id: str,
        *,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        upload_ttl_s: int = 3600,
    ) -> None:
        if not 0 < chunk_bytes <= MAX_CHUNK_BYTES:
            raise ValueError(f"chunk_bytes must be in (0, {MAX_CHUNK_BYTES}], got {chunk_bytes}")
        if upload_ttl_s < 1:
            raise ValueError(f"upload_ttl_s must be >= 1, got {upload_ttl_s}")
        self.run_id = check_name("run_id", run_id)
        self.chunk_bytes = chunk_bytes
        self.upload_ttl_s = upload_ttl_s
        self._client = client
        self._commit = client.register_script(_COMMIT_LUA)
        self.channel = run_key(run_id, "weights", "published")

    # -- keys -------------------------------------------------------------------------------
    def _latest_key(self) -> str:
        return run_key(self.run_id, "weights", "latest")

    def _versions_key(self) -> str:
        return run_key(self.run_id, "weights", "versions")

    def _version_key(self, version: int) -> str:
        return run_key(self.run_id, "weights", "version", version)

    def _pinned_key(self) -> str:
        return run_key(self.run_id, "weights", "pinned")

    def _chunk_key(self, blob_id: str, index: int) -> str:
        return run_key(self.run_id, "weights", "blob", blob_id, index)

    def _write_chunk(self, chunk_key: str, data: bytes) -> None:
        # The TTL reclaims the chunks of a publisher that dies before committing.
        self._client.set(chunk_key, data, ex=self.upload_ttl_s)

    # -- writing ----------------------------------------------------------------------------
    def publish(
        self,
        tensors: dict[str, torch.Tensor],
        *,
        config: dict,
        version: int | None = None,
        keep: int | None = None,
        idempotent: bool = False,
    ) -> int:
        """Store `tensors` with `config` as a new version and move `latest` to it; return the version.

        version: None takes latest + 1 (1 for the first); an explicit version must be newer than
        `latest`, else WeightStoreError (also when a concurrent publisher got there first).
        keep: then `prune(keep)` (None keeps every version).
        idempotent: an explicit `version` already committed with these very bytes and config is
        returned instead of refused: the retry of a publish whose commit went through but whose
        reply was lost with the connection.
        """
        try:
            config_json = json.dumps(config, sort_keys=True)
        except (TypeError, ValueError) as e:
            raise ValueError(f"config must be JSON-serialisable: {e}") from None
        latest = self.latest_version()
        if version is None:
            version = (latest or 0) + 1
        elif not isinstance(version, int) or isinstance(version, bool) or version < 0:
            raise ValueError(f"version must be a non-negative int, got {version!r}")
        blob = pack_tensors(tensors)
        if latest is not None and version <= latest:
            if idempotent and self._committed_as(version, blob, config_json):
                return version
            raise WeightStoreError(f"run {self.run_id!r}: version {version} is not newer than latest {latest}")

        blob_id = uuid.uuid4().hex
        n_chunks = max(1, -(-len(blob) // self.chunk_bytes))
        chunk_keys = [self._chunk_key(blob_id, i) for i in range(n_chunks)]
        fields = {
            "version": version,
            "blob_id": blob_id,
            "sha256": hashlib.sha256(blob).hexdigest(),
            "size": len(blob),
            "n_chunks": n_chunks,
            "chunk_bytes": self.chunk_bytes,
            "config": config_json,
            "created": repr(time.time()),
        }
        try:
            view = memoryview(blob)
            for i, chunk_key in enumerate(chunk_keys):
                self._write_chunk(chunk_key, bytes(view[i * self.chunk_bytes : (i + 1) * self.chunk_bytes]))
        except BaseException:
            self._discard(chunk_keys)
            raise
        # No cleanup if the commit call itself fails: the script may have run with its reply lost,
        # and deleting the chunks would break a committed `latest`. The TTLs reclaim them otherwise.
        args = [version, self.channel, *(x for kv in fields.items() for x in kv)]
        status, value = self._commit(
            keys=[self._latest_key(), self._versions_key(), self._version_key(version), *chunk_keys], args=args
        )
        if status == 1:
            if keep is not None:
                self.prune(keep)
            return version
        self._discard(chunk_keys)
        if status == 0:
            raise WeightStoreError(f"run {self.run_id!r}: version {version} is not newer than latest {value}")
        raise WeightStoreError(
            f"run {self.run_id!r}: chunk {value} of version {version} expired before commit "
            f"(upload slower than upload_ttl_s={self.upload_ttl_s})"
        )

    def _committed_as(self, version: int, blob: bytes, config_json: str) -> bool:
        sha, config = self._client.hmget(self._version_key(version), ["sha256", "config"])
        return sha is not None and sha.decode() == hashlib.sha256(blob).hexdigest() and config.decode() == config_json

    def _discard(self, chunk_keys: list[str]) -> None:
        with contextlib.suppress(redis.RedisError):  # best effort: the upload TTL removes them anyway
            self._client.delete(*chunk_keys)

    def pin(self, version: int) -> None:
        """Keep `version` through `prune` until `unpin` (a queued evaluation of it, say)."""
        self._client.sadd(self._pinned_key(), int(version))

    def unpin(self, version: int) -> None:
        self._client.srem(self._pinned_key(), int(version))

    def pinned(self) -> set[int]:
        return {int(v) for v in self._client.smembers(self._pinned_key())}

    def prune(self, keep: int) -> list[int]:
        """Delete all but the `keep` newest versions (never `latest` nor a pinned one); return the
        deleted versions.

        A reader loading a pruned version at that moment gets WeightStoreError (missing chunk);
        `load()` without a version retries on the new latest. Pin a version before a reader of
        it is queued behind newer publishes.
        """
        if keep < 1:
            raise ValueError(f"keep must be >= 1 (the latest version is always kept), got {keep}")
        latest = self.latest_version()
        versions = [int(v) for v in self._client.zrange(self._versions_key(), 0, -1)]
        pinned = self.pinned()
        doomed = [v for v in versions[:-keep] if v != latest and v not in pinned]
        for v in doomed:
            raw = self._client.hmget(self._version_key(v), ["blob_id", "n_chunks"])
            pipe = self._client.pipeline(transaction=True)
            # The hash goes first (same transaction): nobody starts reading a half-deleted version.
            pipe.delete(self._version_key(v))
            if raw[0] is not None:
                pipe.delete(*(self._chunk_key(raw[0].decode(), i) for i in range(int(raw[1]))))
            pipe.zrem(self._versions_key(), v)
            pipe.execute()
        return doomed

    # -- reading ----------------------------------------------------------------------------
    def latest_version(self) -> int | None:
        """The newest committed version, or None if nothing was published."""
        raw = self._client.get(self._latest_key())
        return None if raw is None else int(raw)

    def versions(self) -> list[int]:
        """All committed versions still stored, oldest first."""
        return [int(v) for v in self._client.zrange(self._versions_key(), 0, -1)]

    def info(self, version: int | None = None) -> WeightInfo:
        """Metadata of `version` (default latest) without loading the tensors."""
        if version is None:
            version = self.latest_version()
            if version is None:
                raise WeightStoreError(f"run {self.run_id!r}: no weights published")
        raw = self._client.hgetall(self._version_key(version))
        if not raw:
            raise WeightStoreError(f"run {self.run_id!r}: version {version} not found")
        f = {k.decode(): v.decode() for k, v in raw.items()}
        return WeightInfo(
            version=int(f["version"]),
            sha256=f["sha256"],
            size=int(f["size"]),
            n_chunks=int(f["n_chunks"]),
            config=json.loads(f["config"]),
            created=float(f["created"]),
            blob_id=f["blob_id"],
        )

    def load(self, version: int | None = None) -> tuple[int, dict[str, torch.Tensor], dict]:
        """Return (version, tensors, config) for `version` (default latest), checksum verified."""
        for _ in range(3):
            target = version if version is not None else self.latest_version()
            try:
                return self._load(self.info(target))
            except WeightStoreError:
                # Only a moving `latest` (pruned under us) is worth retrying.
                if version is not None or self.latest_version() == target:
                    raise
        raise WeightStoreError(f"run {self.run_id!r}: latest version kept changing during load")

    def _load(self, info: WeightInfo) -> tuple[int, dict[str, torch.Tensor], dict]:
        parts: list[bytes] = []
        group = 8  # a few chunks per round trip, without asking Redis for the whole blob at once
        for start in range(0, info.n_chunks, group):
            pipe = self._client.pipeline(transaction=False)
            for i in range(start, min(start + group, info.n_chunks)):
                pipe.get(self._chunk_key(info.blob_id, i))
            for i, part in enumerate(pipe.execute(), start=start):
                if part is None:
                    raise WeightStoreError(f"run {self.run_id!r}: version {info.version} is missing chunk {i}")
                parts.append(part)
        blob = b"".join(parts)
        digest = hashlib.sha256(blob).hexdigest()
        if len(blob) != info.size or digest != info.sha256:
            raise WeightStoreError(
                f"run {self.run_id!r}: version {info.version} is corrupt: sha256 {digest} "
                f"({len(blob)} bytes) != recorded {info.sha256} ({info.size} bytes)"
            )
        try:
            tensors = unpack_tensors(blob)
        except SerializationError as e:
            raise WeightStoreError(f"run {self.run_id!r}: version {info.version}: {e}") from None
        return info.version, tensors, info.config

    def wait_for_newer(self, than: int, timeout: float, *, poll_interval: float = 1.0) -> int | None:
        """Block until a version > `than` is committed; return the latest version, or None on timeout.

        Notifications come by pub/sub; `latest` is also polled every `poll_interval` seconds
        because pub/sub messages are lost while a subscriber is disconnected.
        """
        deadline = time.monotonic() + timeout
        pubsub = self._client.pubsub(ignore_subscribe_messages=True)
        listening = True
        try:
            try:
                pubsub.subscribe(self.channel)
            except redis.ConnectionError:
                listening = False  # fall back to polling alone
            while True:
                # Checked after subscribing, so a publish between the check and the wait is not missed.
                latest = self.latest_version()
                if latest is not None and latest > than:
                    return latest
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                wait = min(remaining, poll_interval)
                if not listening:
                    time.sleep(wait)
                    continue
                try:
                    pubsub.get_message(timeout=wait)  # any message or none: re-read `latest` above
                except redis.ConnectionError:
                    listening = False
        finally:
            pubsub.close()
