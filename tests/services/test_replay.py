"""The replay's layout on a real redis-server: records in blocks, the ring against a slow model of it,
mixed draws, the memory budget, camera images, and what survives a reader's kill -9 and a Redis
restart."""

from __future__ import annotations

import collections
import json
import math
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
import redis
import torch
import zstandard

from services.store import (
    ImageCodec,
    MixedSampler,
    ReplayBuffer,
    ReplayMemoryError,
    SerializationError,
    WeightStore,
    connect,
    local_redis_server,
)
from services.store.images import ImageCoder, image_camera
from services.store.local_redis import free_port
from services.store.memory import parse_bytes, redis_memory
from services.store.replay import PrefetchSampler
from services.store.replay_layout import BLOCK_BYTES
from services.store.retry import Backoff, RedisRetry
from services.store.serialize import RecordLayout
from structrl.wire import DTYPES

BIG = 16376  # float32 values in the wide field: records just under 64 KiB, so a 1 MiB block holds 16


def _rows(ids, *, wide: bool = False) -> dict[str, np.ndarray]:
    """Rows whose every field encodes the row's id, so a mixed-up row cannot pass a check."""
    ids = np.asarray(ids, np.int64)
    out = {"id": ids, "obs": np.repeat(ids[:, None].astype(np.float32), 3, 1), "flag": ids % 2 == 0,
           "chunk": (ids[:, None, None] * np.ones((1, 2, 2))).astype(np.float16)}  # fmt: skip
    if wide:
        out["wide"] = np.repeat(ids[:, None].astype(np.float32), BIG, 1)
    return out


def _consistent(batch: dict[str, np.ndarray]) -> None:
    ids = batch["id"]
    np.testing.assert_array_equal(batch["obs"], np.repeat(ids[:, None].astype(np.float32), 3, 1))
    np.testing.assert_array_equal(batch["flag"], ids % 2 == 0)
    np.testing.assert_array_equal(batch["chunk"][:, 1, 0], ids.astype(np.float16))
    if "wide" in batch:
        assert np.all(batch["wide"] == ids[:, None].astype(np.float32))


# -- records ----------------------------------------------------------------------------------


def test_record_layout_puts_each_field_at_its_offset_little_endian():
    rng = np.random.default_rng(0)
    schema = {name: (name, (2, 3)) for name in DTYPES} | {"scalar": ("float64", ()), "empty": ("int32", (0, 4))}
    arrays = {}
    for name, (dtype, shape) in schema.items():
        a = rng.normal(size=(5, *shape)) * 100
        arrays[name] = (a > 0) if dtype == "bool" else a.astype(dtype)
    layout = RecordLayout(schema)
    data = layout.pack(arrays)
    assert len(data) == 5 * layout.record_bytes
    # the reference: field after field in name order, each row's values as little-endian bytes
    for i in range(5):
        expected = b"".join(arrays[k][i].astype(np.dtype(schema[k][0]).newbyteorder("<")).tobytes()
                            for k in sorted(schema))  # fmt: skip
        assert data[i * layout.record_bytes : (i + 1) * layout.record_bytes] == expected
    out = layout.unpack(data, 5)
    for k, a in arrays.items():
        assert out[k].dtype == a.dtype and out[k].shape == a.shape and out[k].flags.writeable
        assert out[k].flags.c_contiguous and out[k].dtype.isnative
        np.testing.assert_array_equal(out[k], a)
    with pytest.raises(SerializationError, match="truncated"):
        layout.unpack(data[:-1], 5)
    assert RecordLayout({"nothing": ("float32", (0,))}).record_bytes == 1  # every row has an address


def _model_ring(capacity: int, batches: list[tuple[list[str] | None, list[int]]]) -> tuple[list[int], int, set]:
    """The ring by a slow loop: (ids of slots 0..size-1, inserts, remembered transition ids)."""
    slots: dict[int, tuple[int, str | None]] = {}
    known: dict[str, int] = {}
    inserts = 0
    for tids, rows in batches:
        for j, row in enumerate(rows):
            tid = None if tids is None else tids[j]
            if tid is not None and tid in known:
                continue
            slot = inserts % capacity
            if slot in slots and slots[slot][1] is not None:
                known.pop(slots[slot][1], None)  # an overwritten slot forgets its id
            slots[slot] = (row, tid)
            if tid is not None:
                known[tid] = slot
            inserts += 1
    size = min(inserts, capacity)
    return [slots[s][0] for s in range(size)], inserts, set(known)


@pytest.mark.parametrize("capacity", [50, 37])  # 37: the ring's last block is short (37 = 2 x 16 + 5)
def test_the_ring_matches_a_slow_model_across_blocks_wraps_duplicates_and_split_calls(redis_client, capacity):
    rng = np.random.default_rng(capacity)
    buf = ReplayBuffer(redis_client, "ring", capacity=capacity, max_call_bytes=5 * 4 * BIG)  # ~5 rows per call
    assert buf.memory().record_bytes == 0  # no schema yet
    batches: list[tuple[list[str] | None, list[int]]] = []
    next_row = 0
    for step in range(25):
        n = int(rng.choice([1, 3, 16, 20, capacity + 7]))  # some longer than the ring: it wraps inside a call
        rows = list(range(next_row, next_row + n))
        next_row += n
        if step % 3 == 0:
            tids = None
            buf.add(_rows(rows, wide=True))
        else:  # ids, with repeats of earlier ids (retries) and inside the batch
            tids = [f"t{r}" for r in rows]
            for j in rng.choice(n, size=n // 3, replace=True):
                tids[j] = f"t{int(rng.integers(0, max(1, rows[0])))}" if rng.random() < 0.5 else tids[0]
            buf.add_many_idempotent(tids, _rows(rows, wide=True))
        batches.append((tids, rows))
        want_ids, want_inserts, want_known = _model_ring(capacity, batches)
        assert buf.inserts() == want_inserts and buf.size() == len(want_ids)
        stored = buf.rows(np.arange(buf.size()))
        _consistent(stored)
        assert stored["id"].tolist() == want_ids, step
        known = {k.decode() for k in redis_client.hkeys("structrl:replay:ring:ids")}
        assert known == want_known, step
    # every block is allocated whole once, at the ring's real length (the last block is short)
    block = 16
    assert BLOCK_BYTES // buf.memory().record_bytes == block
    assert json.loads(redis_client.get("structrl:replay:ring:schema"))["block_slots"] == block
    lengths = [redis_client.strlen(f"structrl:replay:ring:block:{b}") for b in range(math.ceil(capacity / block))]
    assert lengths == [min(block, capacity - b * block) * buf.memory().record_bytes for b in range(len(lengths))]
    assert buf.memory().block_bytes == sum(lengths)


def test_draws_see_consistent_rows_while_a_writer_laps_the_ring(redis_client, other_client):
    """A sampler's copy of the blocks follows a writer that wraps the ring many times: every row
    drawn is one whole transition that was stored in the ring at the draw."""
    capacity = 40
    writer = ReplayBuffer(other_client, "lap", capacity=capacity)
    writer.add(_rows(range(capacity), wide=True))
    reader = ReplayBuffer(redis_client, "lap", capacity=capacity)
    stop, written = threading.Event(), []

    def write() -> None:
        start = capacity
        while not stop.is_set():
            n = int(np.random.default_rng(start).integers(1, 30))
            writer.add(_rows(range(start, start + n), wide=True))
            start += n
            written.append(start)

    thread = threading.Thread(target=write)
    thread.start()
    rng = np.random.default_rng(0)
    try:
        for _ in range(150):
            before = reader.inserts()
            batch = reader.sample(32, rng)
            after = reader.inserts()
            _consistent(batch)
            # ids run 0, 1, 2, ...: the stored ones at the draw lie in [inserts - capacity, inserts)
            assert batch["id"].min() >= before - capacity and batch["id"].max() < after, (before, after)
    finally:
        stop.set()
        thread.join(10)
    assert written and written[-1] > 5 * capacity  # the writer lapped the ring several times


def test_sampling_is_uniform_in_each_buffer_and_mixed_half_and_half(redis_client):
    online = ReplayBuffer(redis_client, "u-online", capacity=30)
    demo = ReplayBuffer(redis_client, "u-demo", capacity=30)
    online.add(_rows(range(50)))  # wrapped: holds ids 20..49
    demo.add(_rows(range(1000, 1010)))
    sampler = MixedSampler(online, demo)
    counts = collections.Counter()
    rng = np.random.default_rng(3)
    draws = 400
    for _ in range(draws):
        d = sampler.draw(256, rng)
        assert d.rows == (128, 128) and d.inserts == (50, 10)
        ids = d.batch["id"]
        assert np.all((ids[:128] >= 20) & (ids[:128] < 50)) and np.all(ids[128:] >= 1000)  # online rows first
        _consistent(d.batch)
        counts.update(ids.tolist())
    # each id's count is Binomial(draws * 128, 1 / size): within 5 standard deviations
    for lo, hi, size in ((20, 50, 30), (1000, 1010, 10)):
        n, p = draws * 128, 1 / size
        got = np.array([counts[i] for i in range(lo, hi)])
        assert np.all(np.abs(got - n * p) < 5 * math.sqrt(n * p * (1 - p))), got


def test_a_draw_repeated_with_the_same_generator_state_returns_the_same_rows(redis_client):
    online = ReplayBuffer(redis_client, "r-online", capacity=100)
    demo = ReplayBuffer(redis_client, "r-demo", capacity=9)
    online.add(_rows(range(80)))
    demo.add(_rows(range(500, 505)))
    sampler = MixedSampler(online, demo, demo_fraction=0.25)
    rng = np.random.default_rng(7)
    state = rng.bit_generator.state
    first = sampler.sample(64, rng)
    rng.bit_generator.state = state
    fresh = (ReplayBuffer(redis_client, "r-online", capacity=100), ReplayBuffer(redis_client, "r-demo", capacity=9))
    again = MixedSampler(*fresh, demo_fraction=0.25).sample(64, rng)  # another process's sampler, say
    assert first["id"].tolist() == again["id"].tolist() and np.sum(first["id"] >= 500) == 16


def test_a_buffer_in_the_older_layout_is_named_not_misread(redis_client):
    redis_client.set("structrl:replay:old:schema", json.dumps({"x": ["int64", []]}))
    redis_client.set("structrl:replay:old:inserts", 3)
    redis_client.set("structrl:replay:old:slot:0", b"msgpack record")
    buf = ReplayBuffer(redis_client, "old", capacity=4)
    with pytest.raises(ValueError, match="older layout"):
        buf.sample(1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="older layout"):
        buf.add({"x": np.arange(2)})
    buf.clear()
    assert redis_client.keys("structrl:replay:old:*") == []
    assert buf.add({"x": np.arange(2)}) == 2


# -- memory -----------------------------------------------------------------------------------


def test_memory_figures_match_what_redis_reports_for_the_buffers_keys(redis_client):
    buf = ReplayBuffer(redis_client, "mem", capacity=5000)
    buf.add_many_idempotent([f"id-{i}" for i in range(3000)], _rows(range(3000)))
    mem = buf.memory()
    assert mem.size == 3000 and mem.capacity == 5000 and mem.record_bytes == 8 + 12 + 1 + 8
    keys = redis_client.keys("structrl:replay:mem:*")
    measured = sum(redis_client.memory_usage(k, samples=0) for k in keys)
    assert 0.9 * measured < mem.bytes_used < 1.1 * measured, (mem, measured)
    # full: the blocks of the whole capacity, and an index entry per stored id
    assert mem.bytes_at_capacity == pytest.approx(5000 * (29 + mem.index_bytes / 3000), rel=1e-6)


def test_parse_bytes_reads_sizes_as_redis_conf_writes_them():
    assert parse_bytes("2gb") == 2 << 30 and parse_bytes("512MB") == 512 << 20 and parse_bytes("100k") == 100_000
    assert parse_bytes(4096) == 4096 and parse_bytes("77") == 77
    for bad in ("", "2 tb", "-1", "0", "lots"):
        with pytest.raises(ValueError, match="memory"):
            parse_bytes(bad)


def test_a_write_past_the_memory_budget_is_refused_whole_counted_and_nothing_is_evicted():
    with local_redis_server(maxmemory="64mb") as url:
        client = connect(url)
        config = client.config_get("maxmemory*")
        assert config["maxmemory-policy"] == "noeviction" and int(config["maxmemory"]) == 64 << 20
        base = client.info("memory")["used_memory"]
        client.config_set("maxmemory", base + (12 << 20))  # room for a few 1 MiB blocks of 16 records
        store = WeightStore(client, "run")
        store.publish({"w": torch.ones(1000)}, config={})
        buf = ReplayBuffer(client, "full", capacity=1000)
        acked, refused, batch = [], None, 0
        while refused is None:
            ids = [f"b{batch}/{i}" for i in range(16)]
            try:
                buf.add_many_idempotent(ids, _rows(range(batch * 16, batch * 16 + 16), wide=True))
                acked += list(range(batch * 16, batch * 16 + 16))
                batch += 1
            except ReplayMemoryError as e:
                refused = e
        assert len(acked) >= 3 * 16, len(acked)
        assert "maxmemory" in str(refused) and buf.refused == 1
        mem = redis_memory(client)
        assert mem.used_bytes <= mem.max_bytes and mem.oom_refusals == 1 and mem.policy == "noeviction"
        # nothing of the refused call was written, nothing earlier was evicted
        assert buf.inserts() == len(acked) and not client.hexists("structrl:replay:full:ids", ids[0])
        assert buf.rows(np.arange(buf.size()))["id"].tolist() == acked
        assert store.latest_version() == 1 and store.load()[0] == 1
        # Redis refuses other writers loudly too once it is past the budget, and counts them
        client.config_set("maxmemory", 1)
        with pytest.raises(redis.exceptions.OutOfMemoryError):
            store.publish({"w": torch.zeros(10)}, config={})
        with pytest.raises(ReplayMemoryError):
            buf.add(_rows([0], wide=True))
        assert redis_memory(client).oom_refusals == 3 and buf.refused == 2
        # with room again the refused batch goes in as it was, once
        client.config_set("maxmemory", 0)
        assert all(buf.add_many_idempotent(ids, _rows(range(batch * 16, batch * 16 + 16), wide=True)))
        assert buf.inserts() == len(acked) + 16
        client.close()


# -- images -----------------------------------------------------------------------------------


def _scene(rng: np.random.Generator, size: int, mark: int) -> np.ndarray:
    """A smooth synthetic camera frame (gradient floor, a box, sensor noise) with `mark` written
    into the top-left pixels, so a decoded frame names the transition it belongs to."""
    y, x = np.mgrid[0:size, 0:size] / size
    img = np.stack([x * 180 + 40, y * 160 + 50, (x + y) * 90 + 30], -1)
    c, r = rng.uniform(0.2, 0.6, 2)
    img[int(r * size) : int((r + 0.25) * size), int(c * size) : int((c + 0.25) * size)] = rng.uniform(40, 220, 3)
    img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    img[:8, :8] = mark % 256  # a flat patch: kept well by any codec
    return img


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255**2 / mse) if mse else math.inf


def test_image_field_names():
    assert image_camera("obs_images/wrist") == "wrist" and image_camera("next_obs_images/base.cam-1") == "base.cam-1"
    for name in ("images/wrist", "obs_rgb", "obs_images/", "obs_images/a/b", "obs_state"):
        assert image_camera(name) is None


@pytest.mark.parametrize("size", [64, 224])
def test_codecs_round_trip_zstd_and_png_exactly_and_jpeg_within_its_stated_error(size):
    rng = np.random.default_rng(size)
    frames = [_scene(rng, size, i) for i in range(6)]
    assert ImageCodec() == ImageCodec("zstd")  # the default
    for frame in frames:
        data = ImageCodec("png").encode(frame)
        assert data[:4] == b"\x89PNG"
        np.testing.assert_array_equal(ImageCodec("png").decode(data, frame.shape, "f"), frame)
        data = ImageCodec("zstd").encode(frame)
        assert data[:4] == b"\x28\xb5\x2f\xfd" and len(data) < frame.nbytes  # a Zstandard frame, compressed
        assert zstandard.ZstdDecompressor().decompress(data) == frame.tobytes()  # any zstd reader's bytes
        np.testing.assert_array_equal(ImageCodec("zstd").decode(data, frame.shape, "f"), frame)
    for text in (["zstd"], ["png"], ["jpeg", 75]):
        assert ImageCodec.parse(text).describe() == text
    for text in (["webp"], ["zstd", 3], ["jpeg"], []):
        with pytest.raises(ValueError, match="not an image codec"):
            ImageCodec.parse(text)
    by_quality = {}
    for q in (50, 75, 90):
        codec = ImageCodec("jpeg", q)
        encoded = [codec.encode(f) for f in frames]
        errors = [_psnr(codec.decode(e, f.shape, "f"), f) for e, f in zip(encoded, frames, strict=True)]
        by_quality[q] = (np.mean([len(e) for e in encoded]), min(errors))
    assert by_quality[90][1] >= 35.0, by_quality  # the stated error at quality 90
    sizes, psnr = zip(*(by_quality[q] for q in (50, 75, 90)), strict=True)
    # more quality: more bytes, less error
    assert list(sizes) == sorted(sizes) and list(psnr) == sorted(psnr), by_quality
    with pytest.raises(SerializationError, match="not a png"):
        ImageCodec("png").decode(ImageCodec("jpeg").encode(frames[0]), frames[0].shape, "obs_images/wrist")
    with pytest.raises(SerializationError, match=r"is not \[32, 32, 3\]"):
        ImageCodec("png").decode(ImageCodec("png").encode(frames[0]), (32, 32, 3), "f")
    with pytest.raises(ValueError, match="quality"):
        ImageCodec("jpeg", 0)
    with pytest.raises(ValueError, match="png"):
        ImageCodec("webp")  # type: ignore[arg-type]


def test_a_zstd_image_must_declare_its_exact_size_before_it_is_decompressed():
    """A stored value that is not this image's Zstandard frame is an error naming the field, and a
    frame declaring a huge size (a decompression bomb) is refused before anything is allocated."""
    frame = _scene(np.random.default_rng(0), 32, 1)
    codec = ImageCodec("zstd")
    good = codec.encode(frame)
    with pytest.raises(SerializationError, match=r"'obs_images/base'.*not a zstd image"):
        codec.decode(ImageCodec("png").encode(frame), frame.shape, "obs_images/base")
    with pytest.raises(SerializationError, match=r"'f'.*3072 bytes is not \[16, 32, 3\]"):
        codec.decode(good, (16, 32, 3), "f")
    bomb = zstandard.ZstdCompressor().compress(bytes(1 << 24))  # 16 MB of zeros in a few hundred bytes
    with pytest.raises(SerializationError, match=r"'f'.*16777216 bytes is not \[32, 32, 3\]"):
        codec.decode(bomb, frame.shape, "f")
    unsized = zstandard.ZstdCompressor(write_content_size=False).compress(frame.tobytes())
    with pytest.raises(SerializationError, match=r"'f'.*declares no size"):
        codec.decode(unsized, frame.shape, "f")
    with pytest.raises(SerializationError, match=r"'f'.*corrupt"):
        codec.decode(good[:-8], frame.shape, "f")
    with pytest.raises(SerializationError, match=r"uint8 \[H, W, 3\]"):
        codec.encode(frame.astype(np.float32))


def test_images_of_a_transition_stacked_in_one_file_decode_as_each_would_alone():
    """Four 64x64 JPEG frames (two cameras, obs and next obs) share one file and decode to exactly the
    pixels of four separate files; a height that is not a multiple of 8 is kept in files of its own."""
    rng = np.random.default_rng(5)
    jpeg = ImageCodec("jpeg", 90)
    fields = {f"{p}_images/{c}": ((64, 64, 3), jpeg) for p in ("obs", "next_obs") for c in ("base", "wrist")}
    fields["obs_images/side"] = ((60, 64, 3), jpeg)  # 60 rows: 8x8 blocks would span two frames
    fields["obs_images/depthish"] = ((64, 64, 3), ImageCodec("png"))
    coder = ImageCoder(fields, threads=2)
    assert sorted(len(names) for _, _, names in coder.groups) == [1, 1, 4]
    arrays = {k: np.stack([_scene(rng, shape[1], i)[: shape[0]] for i in range(3)]) for k, (shape, _) in fields.items()}
    values = coder.encode_rows(arrays, range(3))
    decoded = coder.decode_values(values)
    for k, (shape, codec) in fields.items():
        for i in range(3):
            alone = codec.decode(codec.encode(arrays[k][i]), shape, k)
            np.testing.assert_array_equal(decoded[k][i], alone)
    four = next(names for _, _, names in coder.groups if len(names) == 4)
    stacked = len(jpeg.encode(np.concatenate([arrays[k][0] for k in four])))
    assert stacked < sum(len(jpeg.encode(arrays[k][0])) for k in four)  # one header instead of four


def _image_rows(ids: list[int], size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = _rows(ids)
    for cam in ("base", "wrist"):
        out[f"obs_images/{cam}"] = np.stack([_scene(rng, size, i) for i in ids])
        out[f"next_obs_images/{cam}"] = np.stack([_scene(rng, size, i + 1) for i in ids])
    return out


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("lossless", ["zstd", "png"])
def test_image_transitions_round_trip_with_their_records_through_mixed_draws(redis_client, threads, lossless):
    rng = np.random.default_rng(threads)
    codecs = {"base": ImageCodec(lossless), "wrist": ImageCodec("jpeg", 90)}
    online = ReplayBuffer(redis_client, "i-online", capacity=12, image_codecs=codecs, decode_threads=threads)
    demo = ReplayBuffer(redis_client, "i-demo", capacity=12, image_codecs=codecs, decode_threads=threads)
    written = _image_rows(list(range(20)), 64, rng)  # wraps: ids 8..19 stay
    online.add_many_idempotent([f"t{i}" for i in range(20)], written)
    demo.add({k: v[:5] for k, v in _image_rows(list(range(100, 105)), 64, rng).items()})
    # readers name no codec: they learn them from the stored schema
    reader_online = ReplayBuffer(redis_client, "i-online", capacity=12, decode_threads=threads)
    reader_demo = ReplayBuffer(redis_client, "i-demo", capacity=12, decode_threads=threads)
    batch = MixedSampler(reader_online, reader_demo).sample(64, np.random.default_rng(0))
    _consistent(batch)
    ids = batch["id"]
    assert np.all((ids[:32] >= 8) & (ids[:32] < 20)) and np.all(ids[32:] >= 100)
    for k in ("obs_images/base", "obs_images/wrist", "next_obs_images/wrist"):
        assert batch[k].shape == (64, 64, 64, 3) and batch[k].dtype == np.uint8
    shift = {"obs_images/base": 0, "obs_images/wrist": 0, "next_obs_images/base": 1, "next_obs_images/wrist": 1}
    for k, d in shift.items():
        assert np.all(batch[k][:, 2, 2, 0] == (ids + d) % 256), k  # each image belongs to its row's record
    online_rows = {i: j for j, i in enumerate(range(20))}
    for j in range(32):  # zstd and PNG exact, JPEG within its error
        i = int(ids[j])
        np.testing.assert_array_equal(batch["obs_images/base"][j], written["obs_images/base"][online_rows[i]])
        assert _psnr(batch["obs_images/wrist"][j], written["obs_images/wrist"][online_rows[i]]) >= 35.0
    # a writer with another codec for a camera is refused, naming it
    jpeg50 = {**codecs, "wrist": ImageCodec("jpeg", 50)}
    other = ReplayBuffer(redis_client, "i-online", capacity=12, image_codecs=jpeg50)
    with pytest.raises(ValueError, match=r"'next_obs_images/wrist'.*jpeg.*50"):
        other.add(_image_rows([50], 64, rng))
    with pytest.raises(ValueError, match=r"uint8 \[H, W, 3\]"):
        online.add({**_image_rows([51], 64, rng), "obs_images/base": np.zeros((1, 64, 64), np.uint8)})
    mem = reader_online.memory()
    assert mem.size == 12 and mem.value_bytes == sum(redis_client.strlen(f"structrl:replay:i-online:slot:{s}")
                                                     for s in range(12))  # fmt: skip
    # a corrupted stored image is an error naming the field, not a garbled frame
    key = "structrl:replay:i-online:slot:0"
    value = redis_client.get(key)
    redis_client.set(key, value[:-10])
    with pytest.raises(SerializationError, match="length header"):
        reader_online.rows([0])


def test_a_writer_naming_no_codec_keeps_the_codec_a_buffer_was_made_with(redis_client):
    """A buffer made with PNG frames (before Zstandard was the default, say) takes a writer that
    names no codec, which then writes PNG; a new buffer's unnamed camera gets the default."""
    rng = np.random.default_rng(11)
    codecs = {"base": ImageCodec("png"), "wrist": ImageCodec("jpeg", 90)}
    made = ReplayBuffer(redis_client, "c-online", capacity=8, image_codecs=codecs)
    made.add(_image_rows([0, 1], 32, rng))
    later = ReplayBuffer(redis_client, "c-online", capacity=8)  # e.g. a server restarted on the buffer
    later.add(_image_rows([2], 32, rng))
    value = redis_client.get("structrl:replay:c-online:slot:2")
    # each camera as the buffer stores it
    assert b"\x89PNG" in value and b"\xff\xd8\xff" in value and b"\x28\xb5\x2f\xfd" not in value
    batch = later.rows([0, 1, 2])
    assert batch["id"].tolist() == [0, 1, 2]
    fresh = ReplayBuffer(redis_client, "c-new", capacity=8)
    written = _image_rows([100], 32, rng)
    fresh.add(written)
    value = redis_client.get("structrl:replay:c-new:slot:0")
    assert b"\x28\xb5\x2f\xfd" in value and b"\x89PNG" not in value
    # an old PNG + JPEG buffer and a new Zstandard one are drawn together, each decoded with its codecs
    batch = MixedSampler(later, fresh).sample(16, rng)
    _consistent(batch)
    assert set(batch["id"][8:].tolist()) == {100}
    np.testing.assert_array_equal(batch["obs_images/base"][8], written["obs_images/base"][0])
    np.testing.assert_array_equal(batch["next_obs_images/wrist"][8], written["next_obs_images/wrist"][0])
    assert np.all(batch["obs_images/base"][:8, 2, 2, 0] == batch["id"][:8] % 256)


def _same_draw(got, want) -> None:
    assert (got.rows, got.inserts) == (want.rows, want.inserts)
    assert got.batch.keys() == want.batch.keys()
    for k, v in want.batch.items():
        np.testing.assert_array_equal(got.batch[k], v, err_msg=k)


def test_prefetched_draws_on_two_decode_threads_equal_the_serial_draws_and_a_failed_draw_is_redrawn(redis_client):
    rng = np.random.default_rng(4)
    codecs = {"base": ImageCodec("png"), "wrist": ImageCodec("jpeg", 90)}
    online = ReplayBuffer(redis_client, "p-online", capacity=16, image_codecs=codecs)
    demo = ReplayBuffer(redis_client, "p-demo", capacity=16, image_codecs=codecs)
    online.add(_image_rows(list(range(16)), 64, rng))
    demo.add(_image_rows(list(range(100, 106)), 64, rng))
    states = [ReplayBuffer(redis_client, f"p-state-{part}", capacity=64) for part in ("online", "demo")]
    states[0].add(_rows(list(range(50))))
    states[1].add(_rows(list(range(200, 210))))

    def sampler(threads: int, prefix: str = "p") -> MixedSampler:
        return MixedSampler(*(ReplayBuffer(redis_client, f"{prefix}-{part}", capacity=64 if prefix != "p" else 16,
                                           decode_threads=threads) for part in ("online", "demo")))  # fmt: skip

    for prefix in ("p", "p-state"):
        serial_sampler, serial_rng = sampler(1, prefix), np.random.default_rng(7)
        want = [serial_sampler.draw(48, serial_rng) for _ in range(5)]
        prefetch = PrefetchSampler(sampler(2, prefix), 48, np.random.default_rng(7))
        got = [prefetch.draw() for _ in range(5)]
        prefetch.close()
        for g, w in zip(got, want, strict=True):
            _same_draw(g, w)
    # a draw that fails (every stored value corrupt) leaves the generator as it was: once the
    # values are back, the next draw is the one the serial loop makes first, then the second
    keys = [f"structrl:replay:p-{part}:slot:{i}" for part, n in (("online", 16), ("demo", 6)) for i in range(n)]
    values = redis_client.mget(keys)
    serial_rng = np.random.default_rng(9)
    want = [sampler(1).draw(48, serial_rng) for _ in range(2)]
    prefetch = PrefetchSampler(sampler(2), 48, np.random.default_rng(9))
    redis_client.mset({k: v[:-10] for k, v in zip(keys, values, strict=True)})
    with pytest.raises(SerializationError):
        prefetch.draw()
    redis_client.mset(dict(zip(keys, values, strict=True)))
    for w in want:
        _same_draw(prefetch.draw(), w)
    prefetch.close()
    with pytest.raises(ValueError, match="n must be"):
        PrefetchSampler(sampler(1), 0, rng)


# -- durability -------------------------------------------------------------------------------

READER = """
import sys, numpy as np
from services.store import MixedSampler, ReplayBuffer, connect
client = connect(sys.argv[1])
sampler = MixedSampler(ReplayBuffer(client, "k-online", capacity=5000), ReplayBuffer(client, "k-demo", capacity=5000))
rng = np.random.default_rng(0)
print("ready", flush=True)
while True:
    sampler.sample(256, rng)
"""


def test_a_reader_killed_mid_draw_and_a_redis_restart_lose_no_acknowledged_transition(tmp_path):
    port, data = free_port(), tmp_path / "redis"
    acked: list[int] = []
    retry = RedisRetry("test", backoff=Backoff(first_s=0.05, max_s=0.2))

    def write(buf: ReplayBuffer, batches: range) -> None:
        for b in batches:
            ids = list(range(b * 64, b * 64 + 64))
            rows = _rows(ids)
            flags = retry(lambda ids=ids, rows=rows: buf.add_many_idempotent([f"x{i}" for i in ids], rows))
            acked.extend(i for i, new in zip(ids, flags, strict=True) if new)

    with local_redis_server(port=port, data_dir=data, persistent=True) as url:
        client = connect(url)
        online = ReplayBuffer(client, "k-online", capacity=5000)
        ReplayBuffer(client, "k-demo", capacity=5000).add(_rows(range(10_000, 10_100)))
        write(online, range(0, 10))
        reader = subprocess.Popen([sys.executable, "-c", READER, url], stdout=subprocess.PIPE, text=True)
        assert reader.stdout.readline().strip() == "ready"
        write(online, range(10, 20))  # while the reader draws
        time.sleep(0.3)
        reader.kill()  # kill -9 in the middle of its draws
        assert reader.wait(10) == -9
        sampler = MixedSampler(online, ReplayBuffer(client, "k-demo", capacity=5000))
        sampler.sample(256, np.random.default_rng(0))  # this sampler's copy of the blocks outlives the restart
        # a writer goes on through a Redis restart, retrying each batch with its ids
        stop = threading.Event()

        def keep_writing() -> None:
            b = 20
            while not stop.is_set():
                write(online, range(b, b + 1))
                b += 1
                time.sleep(0.01)

        writer = threading.Thread(target=keep_writing)
        writer.start()
        time.sleep(0.2)
    # Redis is down (stopped cleanly, its append-only file flushed); it comes back 0.5 s later
    time.sleep(0.5)
    with local_redis_server(port=port, data_dir=data, persistent=True) as url:
        at_restart = len(acked)
        deadline = time.monotonic() + 30
        while len(acked) < at_restart + 5 * 64 and time.monotonic() < deadline:
            time.sleep(0.05)
        stop.set()
        writer.join(30)
        assert not writer.is_alive() and retry.retries > 0 and len(acked) >= at_restart + 5 * 64
        fresh = connect(url)
        again = ReplayBuffer(fresh, "k-online", capacity=5000)
        assert again.inserts() == len(acked) == len(set(acked)) and len(acked) % 64 == 0
        stored = again.rows(np.arange(again.size()))
        assert stored["id"].tolist() == acked  # every acknowledged transition, once, in order
        _consistent(stored)
        # a new reader takes the killed one's place; the old sampler still draws whole, stored rows
        for s in (MixedSampler(again, ReplayBuffer(fresh, "k-demo", capacity=5000)), sampler):
            batch = s.sample(256, np.random.default_rng(1))
            _consistent(batch)
            assert set(batch["id"][:128].tolist()) <= set(acked)
        client.close()
        fresh.close()


def test_transitions_past_the_budget_are_refused_with_507_counted_and_taken_once_there_is_room(tiny_checkpoint):
    import uvicorn

    from services.inference.server import ServeConfig, build_app
    from structrl.client import PolicyClient, PolicyServerError

    ckpt = tiny_checkpoint("PickCube-v1", state_dim=9, name="budget")
    with local_redis_server(maxmemory="64mb") as url:
        client = connect(url)
        app = build_app(ServeConfig(checkpoint=ckpt, replay="m", replay_capacity=100_000), redis_url=url)
        port = free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        try:
            deadline = time.monotonic() + 20
            while not server.started:
                assert thread.is_alive() and time.monotonic() < deadline
                time.sleep(0.02)
            policy = PolicyClient(f"http://127.0.0.1:{port}", retries=0)
            rng = np.random.default_rng(0)
            n, c, d = 256, 5, 7
            f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
            body = {"observation": {"state": f32(n, 9)}, "next_observation": {"state": f32(n, 9)},
                    "action": f32(n, c, d), "rewards": np.zeros((n, c), np.float32), "done": np.zeros(n, bool),
                    "transition_id": [f"r{i}" for i in range(n)]}  # fmt: skip
            assert policy.send_transitions(body)["accepted"] == n
            client.config_set("maxmemory", 1)  # Redis past its budget: every write would cross it
            with pytest.raises(PolicyServerError) as refused:
                policy.send_transitions({**body, "transition_id": [f"s{i}" for i in range(n)]})
            assert refused.value.status == 507 and "maxmemory" in str(refused.value)
            metrics = httpx.get(f"http://127.0.0.1:{port}/metrics").text
            assert f'structrl_inference_transitions_rejected_total{{reason="memory_budget"}} {float(n)}' in metrics
            assert ReplayBuffer(client, "m-online", capacity=100_000).inserts() == n  # nothing of it written
            client.config_set("maxmemory", 0)
            again = policy.send_transitions({**body, "transition_id": [f"s{i}" for i in range(n)]})
            assert again["accepted"] == n and again["online_size"] == 2 * n
            policy.close()
        finally:
            server.should_exit = True
            thread.join(20)
        client.close()
