"""Redis stores against a real redis-server (see conftest.py): no fakeredis, no mocks."""

from __future__ import annotations

import math
import socket
import threading
import time
from urllib.parse import urlparse

import msgpack
import numpy as np
import pytest
import redis
import torch

from services.store import (
    ImageCodec,
    MixedSampler,
    RedisServerError,
    ReplayBuffer,
    RolloutQueue,
    RunRegistry,
    SerializationError,
    WeightStore,
    WeightStoreError,
    connect,
    local_redis_server,
    pack_arrays,
    pack_rows,
    pack_tensors,
    unpack_arrays,
    unpack_tensors,
)
from services.store.local_redis import free_port
from services.store.retry import Backoff, RedisRetry, RedisUnreachableError, require_redis
from structrl.wire import DTYPES

# -- serialisation ----------------------------------------------------------------------------


def _random_array(dtype: np.dtype, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    if dtype == np.bool_:
        return rng.random(shape) < 0.5
    if dtype.kind == "f":
        return rng.standard_normal(shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)


@pytest.mark.parametrize("dtype_name", list(DTYPES))
@pytest.mark.parametrize("shape", [(), (0,), (3, 0, 2), (5,), (2, 3, 4)])
def test_pack_arrays_round_trip(dtype_name, shape):
    rng = np.random.default_rng(0)
    arr = _random_array(np.dtype(dtype_name), shape, rng)
    out, meta = unpack_arrays(pack_arrays({"x": arr}, {"step": 3, "tag": "a", "nested": {"f": 1.5, "l": [1, 2]}}))
    assert meta == {"step": 3, "tag": "a", "nested": {"f": 1.5, "l": [1, 2]}}
    assert out["x"].dtype == arr.dtype and out["x"].shape == arr.shape
    np.testing.assert_array_equal(out["x"], arr)
    assert out["x"].flags.writeable


def test_pack_arrays_normalises_layout_and_byte_order():
    arr = np.arange(12, dtype=">f4").reshape(3, 4).T  # big-endian and not contiguous
    out, meta = unpack_arrays(pack_arrays({"a": arr, "b": np.float32(2.5)}))
    assert meta == {}
    assert out["a"].dtype == np.float32 and out["a"].dtype.isnative
    np.testing.assert_array_equal(out["a"], arr.astype(np.float32))
    assert out["b"].shape == () and out["b"] == 2.5


def test_pack_rows_is_pack_arrays_of_each_row_byte_for_byte():
    rng = np.random.default_rng(1)
    arrays = {name: _random_array(np.dtype(name), (6, 2, 3), rng) for name in DTYPES}
    arrays["big_endian_strided"] = np.arange(36, dtype=">f4").reshape(6, 6)[:, ::2]
    arrays["flat"] = np.arange(6, dtype=np.int64)
    rows = pack_rows(arrays)
    assert rows == [pack_arrays({k: a[i] for k, a in arrays.items()}) for i in range(6)]
    assert pack_rows({"x": np.zeros((0, 3), np.float32)}) == []
    with pytest.raises(SerializationError, match="'b': 4 rows"):
        pack_rows({"a": np.zeros(3), "b": np.zeros(4)})
    with pytest.raises(SerializationError, match="0-d"):
        pack_rows({"a": np.float32(1)})
    with pytest.raises(SerializationError, match="not supported"):
        pack_rows({"a": np.zeros(3, np.uint16)})


def test_unpack_rejects_truncated_and_garbage():
    data = pack_arrays({"obs": np.ones((4, 8), np.float32)}, {"v": 1})
    for cut in (1, len(data) // 2, len(data) - 1):
        with pytest.raises(SerializationError, match="truncated"):
            unpack_arrays(data[:cut])
    with pytest.raises(SerializationError):
        unpack_arrays(b"\xc1\x00garbage")
    with pytest.raises(SerializationError, match="format"):
        unpack_arrays(msgpack.packb([1, 2, 3]))
    with pytest.raises(SerializationError, match="bytes"):
        unpack_arrays("not bytes")  # type: ignore[arg-type]


def _message(**fields) -> bytes:
    return msgpack.packb({"format": 1, "meta": {}, "arrays": fields}, use_bin_type=True)


@pytest.mark.parametrize(
    ("entry", "needle"),
    [
        ({"dtype": "complex64", "shape": [1], "data": b"\0" * 8}, "unknown dtype 'complex64'"),
        ({"dtype": "object", "shape": [1], "data": b"\0" * 8}, "unknown dtype 'object'"),
        ({"dtype": "float32", "shape": [2, 3], "data": b"\0" * 20}, "20 bytes do not match shape"),
        ({"dtype": "float32", "shape": [-1], "data": b""}, "shape"),
        ({"dtype": "float32", "shape": [True], "data": b"\0" * 4}, "shape"),
        ({"dtype": "float32", "shape": [1], "data": "text"}, "data must be bytes"),
        ({"dtype": "float32", "shape": [1]}, "missing"),
        ([1, 2], "expected a map"),
    ],
)
def test_unpack_names_the_malformed_field(entry, needle):
    good = {"dtype": "uint8", "shape": [2], "data": b"\1\2"}
    with pytest.raises(SerializationError, match="field 'act'") as info:
        unpack_arrays(_message(ok=good, act=entry))
    assert needle in str(info.value)


def test_pack_rejects_unsupported_values():
    with pytest.raises(SerializationError, match=r"field 'z'.*complex"):
        pack_arrays({"z": np.zeros(2, np.complex64)})
    with pytest.raises(SerializationError, match="field 's'"):
        pack_arrays({"s": np.array(["a", "b"])})
    with pytest.raises(SerializationError, match="field 'o'"):
        pack_arrays({"o": np.array([object()], dtype=object)})
    with pytest.raises(SerializationError, match="meta"):
        pack_arrays({"x": np.zeros(1)}, {"bad": {1, 2}})


def test_pack_tensors_round_trip():
    lin = torch.nn.Linear(3, 3)
    tensors = {
        "w": torch.randn(4, 5),
        "half": torch.randn(3).to(torch.bfloat16),
        "idx": torch.arange(6).reshape(2, 3),
        "mask": torch.tensor([True, False]),
        "scalar": torch.tensor(2.0),
        "view": torch.randn(4, 6)[:, 1:3],  # non-contiguous
        "tied_a": lin.weight,  # two names for one storage, as with tied embeddings
        "tied_b": lin.weight,
    }
    out = unpack_tensors(pack_tensors(tensors))
    assert set(out) == set(tensors)
    for name, t in tensors.items():
        assert out[name].dtype == t.dtype
        torch.testing.assert_close(out[name], t.detach())
    with pytest.raises(SerializationError, match="safetensors"):
        unpack_tensors(pack_tensors(tensors)[:-10])
    with pytest.raises(SerializationError, match="field 'n'"):
        pack_tensors({"n": np.zeros(2)})  # type: ignore[dict-item]


# -- local redis-server -----------------------------------------------------------------------


def _port_refuses(url: str) -> bool:
    port = urlparse(url).port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_local_redis_server_stops_on_exit_and_on_error():
    with local_redis_server() as url:
        client = connect(url)
        assert client.ping()
        client.close()
    assert _port_refuses(url)
    with pytest.raises(KeyError), local_redis_server() as url:
        raise KeyError("boom")
    assert _port_refuses(url)


def test_local_redis_server_explicit_port_and_missing_binary(monkeypatch):
    port = free_port()
    with local_redis_server(port=port) as url:
        assert url == f"redis://127.0.0.1:{port}/0"
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(RedisServerError, match="not installed"), local_redis_server():
        pass


def test_backoff_doubles_up_to_its_cap_and_resets():
    b = Backoff(first_s=0.001, max_s=0.004)
    assert [b.sleep() for _ in range(4)] == [0.001, 0.002, 0.004, 0.004]  # min(first * 2^k, max)
    b.reset()
    assert b.delay_s == 0.001
    with pytest.raises(ValueError, match="first_s"):
        Backoff(first_s=1.0, max_s=0.5)


def test_redis_retry_waits_out_an_outage_and_raises_command_errors_at_once(tmp_path):
    port = free_port()
    with local_redis_server(port=port, data_dir=tmp_path, persistent=True) as url:
        client = connect(url)
        client.set("k", b"before")
    # Redis is down now; it comes back on the same port, with its data, 1 s later
    back, done = threading.Event(), threading.Event()

    def restart():
        time.sleep(1.0)
        with local_redis_server(port=port, data_dir=tmp_path, persistent=True):
            back.set()
            done.wait(30.0)

    server = threading.Thread(target=restart, daemon=True)
    server.start()
    counted = []
    retry = RedisRetry("test", on_retry=lambda: counted.append(1), backoff=Backoff(first_s=0.05, max_s=0.2))
    assert retry(lambda: client.get("k")) == b"before"
    assert back.is_set() and retry.retries == len(counted) > 0 and retry.waited_s >= 0.5
    with pytest.raises(redis.ResponseError):  # Redis answered: a rejected command is not retried
        retry(lambda: client.execute_command("NO-SUCH-COMMAND"))
    assert retry.retries == len(counted)
    client.close()
    done.set()
    server.join(timeout=30.0)


def test_require_redis_names_the_url_and_where_it_came_from():
    url = f"redis://127.0.0.1:{free_port()}/0"
    with pytest.raises(RedisUnreachableError, match=rf"cannot reach Redis at {url} \(REDIS_URL\)"):
        require_redis(url, source="REDIS_URL", timeout_s=1.0)
    with local_redis_server() as up:
        require_redis(up, source="REDIS_URL")
    secret = f"redis://user:s3cret@127.0.0.1:{free_port()}/0"
    with pytest.raises(RedisUnreachableError) as err:
        require_redis(secret, source="REDIS_URL", timeout_s=1.0)
    assert "s3cret" not in str(err.value) and "redis://user:***@127.0.0.1" in str(err.value)


def test_local_redis_server_persistence(tmp_path):
    with pytest.raises(ValueError, match="data_dir"), local_redis_server(persistent=True):
        pass
    with local_redis_server(data_dir=tmp_path, persistent=True) as url:
        client = connect(url)
        client.set("k", b"v\x00bytes")
        ReplayBuffer(client, "demo", capacity=4).add({"x": np.arange(3, dtype=np.int64)})
        client.close()
    with local_redis_server(data_dir=tmp_path, persistent=True) as url:
        client = connect(url)
        assert client.get("k") == b"v\x00bytes"
        assert ReplayBuffer(client, "demo", capacity=4).size() == 3
        client.close()
    # Without persistence the same data_dir keeps nothing across a restart.
    volatile = tmp_path / "volatile"
    for expected in (None, None):
        with local_redis_server(data_dir=volatile) as url:
            client = connect(url)
            assert client.get("k") == expected
            client.set("k", b"v")
            client.close()


# -- weight store -----------------------------------------------------------------------------


def _weights(seed: int) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(32, 64), torch.nn.LayerNorm(64), torch.nn.Linear(64, 8))
    out = dict(model.state_dict())
    out["bf16"] = torch.randn(7).to(torch.bfloat16)
    out["steps"] = torch.tensor([seed, 2 * seed], dtype=torch.int64)
    return out


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert set(a) == set(b)
    for k in a:
        assert a[k].dtype == b[k].dtype
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_weights_round_trip_chunked(redis_client):
    store = WeightStore(redis_client, "run1", chunk_bytes=1000)
    assert store.latest_version() is None
    with pytest.raises(WeightStoreError, match="no weights"):
        store.load()
    w1, config = _weights(1), {"model": {"width": 64}, "lr": 3e-4}
    assert store.publish(w1, config=config) == 1
    info = store.info()
    assert info.n_chunks > 5 and info.size > 5000 and len(info.sha256) == 64
    version, tensors, loaded_config = store.load()
    assert version == 1 and loaded_config == config
    _assert_same(tensors, w1)
    assert store.publish(_weights(2), config={"step": 2}) == 2
    _assert_same(store.load(1)[1], w1)
    _assert_same(store.load()[1], _weights(2))
    # Another run under the same Redis is independent.
    assert WeightStore(redis_client, "run2").latest_version() is None
    with pytest.raises(ValueError, match="JSON"):
        store.publish(w1, config={"bad": object()})


def test_weights_versions_only_move_forward(redis_client):
    store = WeightStore(redis_client, "run1", chunk_bytes=4096)
    store.publish(_weights(1), config={})
    store.publish(_weights(2), config={})
    for stale in (1, 2):
        with pytest.raises(WeightStoreError, match="not newer"):
            store.publish(_weights(3), config={}, version=stale)
    assert store.publish(_weights(3), config={}, version=10) == 10
    assert store.publish(_weights(4), config={}) == 11
    assert store.versions() == [1, 2, 10, 11]
    # Refused publishes leave no chunks behind: only the four committed blobs remain.
    chunks = sum(store.info(v).n_chunks for v in store.versions())
    assert len(list(redis_client.scan_iter(match="structrl:run:run1:weights:blob:*"))) == chunks


def test_an_idempotent_publish_returns_a_version_committed_with_the_same_bytes(redis_client):
    """The retry of a publish whose reply was lost finds its own commit; anything else at a
    committed version is still refused."""
    store = WeightStore(redis_client, "run1", chunk_bytes=4096)
    assert store.publish(_weights(1), config={"a": 1}, version=3) == 3
    assert store.publish(_weights(1), config={"a": 1}, version=3, idempotent=True) == 3
    for tensors, config in ((_weights(2), {"a": 1}), (_weights(1), {"a": 2})):
        with pytest.raises(WeightStoreError, match="not newer"):
            store.publish(tensors, config=config, version=3, idempotent=True)
    with pytest.raises(WeightStoreError, match="not newer"):
        store.publish(_weights(1), config={"a": 1}, version=3)
    with pytest.raises(WeightStoreError, match="not newer"):  # an older version is not "this one"
        store.publish(_weights(1), config={"a": 1}, version=2, idempotent=True)
    # refused publishes leave no chunks behind: only version 3's blob remains
    chunks = list(redis_client.scan_iter(match="structrl:run:run1:weights:blob:*"))
    assert store.versions() == [3] and len(chunks) == store.info(3).n_chunks > 1


def test_weights_corrupt_or_missing_chunk_raises(redis_client):
    store = WeightStore(redis_client, "run1", chunk_bytes=1000)
    store.publish(_weights(1), config={})
    info = store.info()
    chunk = store._chunk_key(info.blob_id, 2)
    good = redis_client.get(chunk)
    redis_client.set(chunk, bytes([good[0] ^ 0xFF]) + good[1:])
    with pytest.raises(WeightStoreError, match="corrupt: sha256"):
        store.load()
    redis_client.delete(chunk)
    with pytest.raises(WeightStoreError, match="missing chunk 2"):
        store.load(1)


class _CrashingStore(WeightStore):
    """Dies after writing `after` chunks; with cleanup=False it leaves them behind like a SIGKILL."""

    def __init__(self, *args, after: int, cleanup: bool, **kwargs):
        super().__init__(*args, **kwargs)
        self.after, self.cleanup, self.written = after, cleanup, 0

    def _write_chunk(self, chunk_key, data):
        if self.written == self.after:
            raise RuntimeError("publisher crashed")
        self.written += 1
        super()._write_chunk(chunk_key, data)

    def _discard(self, chunk_keys):
        if self.cleanup:
            super()._discard(chunk_keys)


@pytest.mark.parametrize("cleanup", [True, False])
def test_weights_crash_mid_upload_leaves_latest(redis_client, cleanup):
    WeightStore(redis_client, "run1", chunk_bytes=1000).publish(_weights(1), config={"v": 1})
    crashing = _CrashingStore(redis_client, "run1", chunk_bytes=1000, upload_ttl_s=600, after=3, cleanup=cleanup)
    with pytest.raises(RuntimeError, match="crashed"):
        crashing.publish(_weights(2), config={"v": 2})
    store = WeightStore(redis_client, "run1")
    assert store.latest_version() == 1 and store.versions() == [1]
    version, tensors, config = store.load()
    assert version == 1 and config == {"v": 1}
    _assert_same(tensors, _weights(1))
    # Committed chunks are permanent; the dead upload's chunks are gone or expire on their own.
    committed = store.info(1).blob_id
    orphans = 0
    for k in redis_client.scan_iter(match="structrl:run:run1:weights:blob:*"):
        ttl = redis_client.ttl(k)
        if committed in k.decode():
            assert ttl == -1
        else:
            orphans += 1
            assert 0 < ttl <= 600
    assert orphans == (0 if cleanup else 3)


def test_weights_readers_never_see_a_partial_upload(redis_client, other_client):
    store = WeightStore(redis_client, "run1", chunk_bytes=1000)
    store.publish(_weights(1), config={})
    reached, release = threading.Event(), threading.Event()

    class PausingStore(WeightStore):
        def _write_chunk(self, chunk_key, data):
            if chunk_key.endswith(":2"):
                reached.set()
                release.wait(10)
            super()._write_chunk(chunk_key, data)

    writer = PausingStore(other_client, "run1", chunk_bytes=1000)
    result = []
    thread = threading.Thread(target=lambda: result.append(writer.publish(_weights(2), config={})))
    thread.start()
    assert reached.wait(10)
    assert store.latest_version() == 1
    _assert_same(store.load()[1], _weights(1))
    release.set()
    thread.join(10)
    assert result == [2] and store.latest_version() == 2
    _assert_same(store.load()[1], _weights(2))


def test_wait_for_newer_notified_from_another_thread(redis_client, other_client):
    store = WeightStore(redis_client, "run1")
    store.publish(_weights(1), config={})
    assert store.wait_for_newer(0, timeout=5) == 1  # already newer: no wait
    t0 = time.monotonic()
    assert store.wait_for_newer(1, timeout=0.3) is None
    assert 0.25 < time.monotonic() - t0 < 2

    publisher = WeightStore(other_client, "run1")
    timer = threading.Timer(0.3, lambda: publisher.publish(_weights(2), config={}))
    timer.start()
    t0 = time.monotonic()
    # A polling interval far beyond the timeout: only the notification can wake the waiter in time.
    assert store.wait_for_newer(1, timeout=10, poll_interval=60) == 2
    assert time.monotonic() - t0 < 5
    timer.join()

    # A pointer moved without a notification (a lost message) is found by polling.
    timer = threading.Timer(0.3, lambda: redis_client.set(store._latest_key(), 3))
    timer.start()
    assert store.wait_for_newer(2, timeout=10, poll_interval=0.1) == 3
    timer.join()


def test_prune_keeps_latest(redis_client):
    store = WeightStore(redis_client, "run1", chunk_bytes=2000)
    for seed in range(1, 6):
        store.publish(_weights(seed), config={"seed": seed})
    with pytest.raises(ValueError, match="keep"):
        store.prune(0)
    assert store.prune(keep=2) == [1, 2, 3]
    assert store.versions() == [4, 5]
    with pytest.raises(WeightStoreError, match="not found"):
        store.load(1)
    version, tensors, config = store.load()
    assert version == 5 and config == {"seed": 5}
    _assert_same(tensors, _weights(5))
    chunks = store.info(4).n_chunks + store.info(5).n_chunks
    assert len(list(redis_client.scan_iter(match="structrl:run:run1:weights:blob:*"))) == chunks
    assert store.prune(keep=1) == [4] and store.versions() == [5]
    assert store.prune(keep=1) == []


def test_prune_spares_pinned_versions_until_unpinned(redis_client):
    store = WeightStore(redis_client, "run1", chunk_bytes=2000)
    for seed in range(1, 5):
        store.publish(_weights(seed), config={"seed": seed})
    store.pin(2)
    assert store.pinned() == {2}
    assert store.prune(keep=1) == [1, 3] and store.versions() == [2, 4]
    _assert_same(store.load(2)[1], _weights(2))  # a queued reader of version 2 still finds it whole
    store.unpin(2)
    assert store.pinned() == set() and store.prune(keep=1) == [2] and store.versions() == [4]


# -- rollout queue ----------------------------------------------------------------------------


def _batch(value: float, n: int = 4) -> dict[str, np.ndarray]:
    return {"obs": np.full((n, 3), value, np.float32), "done": np.zeros(n, bool)}


def test_rollout_push_pop_depth(redis_client):
    queue = RolloutQueue(redis_client, "run1", max_staleness=2)
    for i in range(5):
        queue.push(_batch(i), version=7, worker_id=f"w{i}", meta={"episode": i})
    assert queue.depth() == 5
    first = queue.pop(current_version=7, max_items=2, timeout=0)
    assert [b.worker_id for b in first] == ["w0", "w1"] and queue.depth() == 3
    rest = queue.pop(current_version=7, max_items=10, timeout=1)
    assert [b.worker_id for b in rest] == ["w2", "w3", "w4"] and queue.depth() == 0
    batch = rest[0]
    assert batch.version == 7 and batch.meta["episode"] == 2 and "pushed_at" in batch.meta
    np.testing.assert_array_equal(batch.arrays["obs"], _batch(2)["obs"])
    assert batch.arrays["done"].dtype == bool
    assert queue.dropped_stale() == 0
    with pytest.raises(ValueError, match="reserved"):
        queue.push(_batch(0), version=1, worker_id="w", meta={"version": 3})


def test_rollout_staleness_drops_are_counted(redis_client):
    queue = RolloutQueue(redis_client, "run1", max_staleness=2)
    for version in range(1, 7):
        queue.push(_batch(version), version=version, worker_id="w")
    fresh = queue.pop(current_version=6, max_items=10, timeout=0)
    assert [b.version for b in fresh] == [4, 5, 6]
    assert queue.dropped_stale() == 3 and queue.depth() == 0
    # Without waiting, a pop still looks past a run of stale batches to the fresh one behind them.
    for version in (1, 2, 3, 6):
        queue.push(_batch(version), version=version, worker_id="w")
    assert [b.version for b in queue.pop(current_version=6, max_items=2, timeout=0)] == [6]
    assert queue.dropped_stale() == 6
    # Malformed items are skipped and counted separately rather than stopping the learner.
    redis_client.rpush("structrl:run:run1:rollouts:queue", b"garbage")
    queue.push(_batch(0), version=6, worker_id="w")
    assert [b.version for b in queue.pop(current_version=6, max_items=10, timeout=0)] == [6]
    assert queue.dropped_malformed() == 1 and queue.dropped_stale() == 6


def test_rollout_pop_blocks_until_fresh(redis_client, other_client):
    queue = RolloutQueue(redis_client, "run1", max_staleness=0)
    t0 = time.monotonic()
    assert queue.pop(current_version=3, max_items=4, timeout=0.2) == []
    assert time.monotonic() - t0 >= 0.19
    queue.push(_batch(0), version=1, worker_id="old")  # stale: dropped, and the wait goes on
    pusher = RolloutQueue(other_client, "run1", max_staleness=0)
    timer = threading.Timer(0.3, lambda: pusher.push(_batch(1), version=3, worker_id="new"))
    timer.start()
    t0 = time.monotonic()
    got = queue.pop(current_version=3, max_items=4, timeout=10)
    assert [b.worker_id for b in got] == ["new"] and time.monotonic() - t0 < 5
    assert queue.dropped_stale() == 1
    timer.join()


def test_rollout_frames_are_decoded_after_the_staleness_filter(redis_client):
    """A stale batch is dropped before its image files are read: with corrupt files it is counted
    stale, while a fresh batch with corrupt files is dropped and counted malformed."""
    queue = RolloutQueue(redis_client, "run1", max_staleness=1, image_codec=ImageCodec("png"))
    frames = np.random.default_rng(0).integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    queue.push({**_batch(0), "images/base": frames}, version=5, worker_id="good")
    entry = {"images/base": {"shape": [3, 8, 8, 3], "codec": ["png"]}}
    corrupt = {**_batch(0), "images/base": np.frombuffer(b"\x89PNG\r\n\x1a\n not a png", np.uint8)}
    for version, worker in ((2, "stale"), (5, "fresh")):
        meta = {"version": version, "worker_id": worker, "frames": entry}
        redis_client.rpush("structrl:run:run1:rollouts:queue", pack_arrays(corrupt, meta))
    [batch] = queue.pop(current_version=5, max_items=10, timeout=0)
    assert batch.worker_id == "good" and np.array_equal(batch.arrays["images/base"], frames)
    assert queue.dropped_stale() == 1 and queue.dropped_malformed() == 1
    # a `frames` entry that is not one is malformed whatever the batch's version
    redis_client.rpush("structrl:run:run1:rollouts:queue",
                       pack_arrays(corrupt, {"version": 2, "worker_id": "w", "frames": ["images/base"]}))  # fmt: skip
    assert queue.pop(current_version=5, max_items=10, timeout=0) == []
    assert queue.dropped_stale() == 1 and queue.dropped_malformed() == 2


# -- replay buffers ---------------------------------------------------------------------------


def _transitions(ids: range) -> dict[str, np.ndarray]:
    n = len(ids)
    return {
        "id": np.asarray(ids, dtype=np.int64),
        "obs": np.tile(np.asarray(ids, np.float32)[:, None], (1, 3)),
        "action": np.zeros((n, 2, 2), np.float32),
        "done": np.zeros(n, bool),
    }


def test_replay_ring_overwrites_oldest(redis_client):
    buf = ReplayBuffer(redis_client, "online", capacity=5)
    assert buf.size() == 0
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1, np.random.default_rng(0))
    assert buf.add(_transitions(range(3))) == 3
    assert buf.add(_transitions(range(3, 8))) == 8
    assert buf.size() == 5 and buf.inserts() == 8
    batch = buf.sample(500, np.random.default_rng(0))
    assert set(batch["id"].tolist()) == {3, 4, 5, 6, 7}
    assert batch["obs"].shape == (500, 3) and batch["action"].shape == (500, 2, 2) and batch["done"].shape == (500,)
    np.testing.assert_array_equal(batch["obs"][:, 0], batch["id"].astype(np.float32))
    # A batch larger than one script call's byte budget is written in several calls.
    split = ReplayBuffer(redis_client, "split", capacity=16, max_call_bytes=300)
    assert split.add(_transitions(range(12))) == 12
    assert set(split.sample(600, np.random.default_rng(0))["id"].tolist()) == set(range(12))


def test_replay_sampling_is_uniform(redis_client):
    capacity, n = 20, 20_000
    buf = ReplayBuffer(redis_client, "online", capacity=capacity)
    buf.add(_transitions(range(capacity)))
    counts = np.bincount(buf.sample(n, np.random.default_rng(1))["id"], minlength=capacity)
    # Each count is Binomial(n, 1/K): 5 standard deviations make a false failure ~1e-5 over all slots.
    p = 1 / capacity
    tolerance = 5 * math.sqrt(n * p * (1 - p))
    assert counts.min() > 0
    assert np.all(np.abs(counts - n * p) < tolerance), (counts, tolerance)
    # A partly filled ring samples only the filled slots.
    part = ReplayBuffer(redis_client, "partial", capacity=10)
    part.add(_transitions(range(4)))
    assert set(part.sample(400, np.random.default_rng(2))["id"].tolist()) == {0, 1, 2, 3}


def test_replay_add_idempotent(redis_client):
    buf = ReplayBuffer(redis_client, "online", capacity=2)
    one = {k: v[0] for k, v in _transitions(range(1)).items()}
    assert buf.add_idempotent("ep0/t0", one) is True
    assert buf.add_idempotent("ep0/t0", one) is False
    assert buf.size() == 1 and buf.inserts() == 1
    assert buf.add_idempotent("ep0/t1", one) is True and buf.size() == 2
    # Once its slot is overwritten an id is forgotten, so the id index stays within the capacity.
    buf.add(_transitions(range(2)))
    assert redis_client.hlen("structrl:replay:online:ids") == 0
    assert buf.add_idempotent("ep0/t0", one) is True
    assert redis_client.hlen("structrl:replay:online:ids") <= 2


def test_replay_rejects_mismatches_and_writes_nothing(redis_client):
    buf = ReplayBuffer(redis_client, "online", capacity=8)
    buf.add(_transitions(range(2)))
    good = _transitions(range(2))
    bad_cases = {
        "obs": {**good, "obs": np.zeros((2, 4), np.float32)},  # shape
        "action": {**good, "action": np.zeros((2, 2, 2), np.float64)},  # dtype
        "done": {k: v for k, v in good.items() if k != "done"},  # missing field
        "extra": {**good, "extra": np.zeros(2, np.float32)},  # unexpected field
        "id": {**good, "id": np.arange(3, dtype=np.int64)},  # leading axis
        "c": {**good, "c": np.zeros(2, np.complex64)},  # unsupported dtype
    }
    for field, bad in bad_cases.items():
        with pytest.raises(ValueError, match=repr(field)):
            buf.add(bad)
    one_bad = {k: v[0] for k, v in bad_cases["obs"].items()}
    with pytest.raises(ValueError, match="'obs'"):
        buf.add_idempotent("t-bad", one_bad)
    assert buf.inserts() == 2
    assert buf.add_idempotent("t-bad", {k: v[0] for k, v in good.items()}) is True  # the id was not recorded
    # A rejected first add fixes no schema.
    fresh = ReplayBuffer(redis_client, "fresh", capacity=4)
    with pytest.raises(ValueError, match="'b'"):
        fresh.add({"a": np.zeros(2), "b": np.zeros(3)})
    assert fresh.size() == 0
    fresh.add({"a": np.zeros((1, 5), np.float32)})
    assert fresh.size() == 1


def test_replay_is_durable_across_objects(redis_client):
    ReplayBuffer(redis_client, "online", capacity=6).add(_transitions(range(4)))
    reopened = ReplayBuffer(redis_client, "online", capacity=6)
    assert reopened.size() == 4
    assert set(reopened.sample(200, np.random.default_rng(0))["id"].tolist()) == {0, 1, 2, 3}
    with pytest.raises(ValueError, match="'obs'"):  # the schema is remembered too
        reopened.add({**_transitions(range(1)), "obs": np.zeros((1, 9), np.float32)})
    with pytest.raises(ValueError, match="capacity 6"):
        ReplayBuffer(redis_client, "online", capacity=7)
    assert ReplayBuffer(redis_client, "other", capacity=6).size() == 0
    reopened.clear()
    assert ReplayBuffer(redis_client, "online", capacity=7).size() == 0


def test_mixed_sampler_fractions(redis_client):
    online = ReplayBuffer(redis_client, "online", capacity=50)
    demo = ReplayBuffer(redis_client, "demo", capacity=50)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="empty"):
        MixedSampler(online, demo).sample(8, rng)
    src = lambda n, value: {"src": np.full(n, value, np.int8), "obs": np.zeros((n, 3), np.float32)}  # noqa: E731
    online.add(src(10, 0))
    assert np.all(MixedSampler(online, demo).sample(64, rng)["src"] == 0)  # demo empty: all online
    demo.add(src(30, 1))
    batch = MixedSampler(online, demo).sample(100, rng)
    assert batch["obs"].shape == (100, 3)
    assert np.sum(batch["src"] == 1) == 50 and np.sum(batch["src"] == 0) == 50
    assert np.sum(MixedSampler(online, demo, demo_fraction=0.25).sample(64, rng)["src"] == 1) == 16
    only_demo = ReplayBuffer(redis_client, "empty-online", capacity=5)
    assert np.all(MixedSampler(only_demo, demo).sample(32, rng)["src"] == 1)  # online empty: all demo
    with pytest.raises(ValueError, match="demo_fraction"):
        MixedSampler(online, demo, demo_fraction=1.5)


# -- run registry -----------------------------------------------------------------------------


def test_run_registry_round_trip(redis_client):
    registry = RunRegistry(redis_client)
    assert registry.list_runs() == []
    registry.create("run-a", {"algo": "ppo", "noise": {"rho": 0.9}})
    registry.create("run-b", {"algo": "awac"})
    with pytest.raises(ValueError, match="already exists"):
        registry.create("run-a", {})
    assert registry.list_runs() == ["run-a", "run-b"]
    run = registry.get("run-a")
    assert run["config"] == {"algo": "ppo", "noise": {"rho": 0.9}} and run["status"] == "created"
    assert run["summary"] == {}
    registry.set_status("run-a", "running")
    registry.update_summary("run-a", {"success": 0.5, "step": 100})
    registry.update_summary("run-a", {"success": 0.75, "curve": [0.1, 0.2]})  # merged key by key
    run = registry.get("run-a")
    assert run["status"] == "running" and run["updated"] >= run["created"]
    assert run["summary"] == {"success": 0.75, "step": 100, "curve": [0.1, 0.2]}
    with pytest.raises(ValueError, match="status"):
        registry.set_status("run-a", "paused")
    for call in (
        lambda: registry.get("nope"),
        lambda: registry.set_status("nope", "failed"),
        lambda: registry.update_summary("nope", {"x": 1}),
    ):
        with pytest.raises(KeyError, match="nope"):
            call()
    with pytest.raises(ValueError, match="run_id"):
        registry.create("bad:id", {})


def test_a_batch_with_ids_is_written_once_even_across_retries_and_split_calls(redis_client):
    rng = np.random.default_rng(0)
    batch = {"x": rng.normal(size=(6, 3)).astype(np.float32), "k": np.arange(6)}
    # tiny max_call_bytes: every record is its own script call
    buf = ReplayBuffer(redis_client, "ids", capacity=100, max_call_bytes=1)
    ids = ["a", "b", "a", "c", "d", "e"]  # "a" repeats inside the batch
    assert buf.add_many_idempotent(ids, batch) == [True, True, False, True, True, True]
    assert buf.size() == 5
    assert buf.add_many_idempotent(ids, batch) == [False] * 6  # a retry writes nothing
    stored = buf.sample(200, np.random.default_rng(1))
    assert set(stored["k"].tolist()) == {0, 1, 3, 4, 5}  # the first "a" (k=0) was kept, not the repeat
    assert buf.add_many_idempotent(["z"], {"x": batch["x"][:1], "k": batch["k"][:1]}) == [True]
    with pytest.raises(ValueError, match="2 transition ids for 6"):
        buf.add_many_idempotent(["p", "q"], batch)
    with pytest.raises(ValueError, match="non-empty"):
        buf.add_many_idempotent(["p", "", "q", "r", "s", "t"], batch)
    with pytest.raises(ValueError, match="field 'x'"):
        buf.add_many_idempotent(list("pqrstu"), {"x": np.zeros((6, 4), np.float32), "k": batch["k"]})
    assert buf.size() == 6
