"""structrl.wire: nested msgpack with raw numpy buffers, and nothing else decoded."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from structrl.wire import DTYPES, WireError, packb, unpackb


def test_nested_structures_round_trip_with_exact_arrays():
    rng = np.random.default_rng(0)
    obj = {
        "observation": {"state": rng.normal(size=(2, 5)).astype(np.float32), "instruction": "pick"},
        "ids": ["a", "b"],
        "flags": np.array([True, False]),
        "rgb": rng.integers(0, 255, size=(1, 4, 4, 3), dtype=np.uint8),
        "scalar": np.float64(2.5),
        "seed": 7,
        "list_of_arrays": [np.arange(3, dtype=np.int16), np.zeros((0, 2), np.float64)],
    }
    out = unpackb(packb(obj))
    assert out["observation"]["instruction"] == "pick" and out["ids"] == ["a", "b"] and out["seed"] == 7
    pairs = [(obj["observation"]["state"], out["observation"]["state"]), (obj["flags"], out["flags"]),
             (obj["rgb"], out["rgb"]), *zip(obj["list_of_arrays"], out["list_of_arrays"], strict=True)]  # fmt: skip
    for a, b in pairs:
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    assert out["scalar"].shape == () and float(out["scalar"]) == 2.5


@pytest.mark.parametrize("dtype", list(DTYPES))
def test_big_endian_arrays_arrive_in_native_order(dtype):
    a = np.arange(6).astype(np.dtype(dtype).newbyteorder(">")).reshape(2, 3)
    np.testing.assert_array_equal(unpackb(packb({"a": a}))["a"], a)


def test_malformed_and_hostile_messages_are_refused():
    with pytest.raises(WireError, match="not a valid msgpack"):
        unpackb(b"\xc1")
    with pytest.raises(WireError, match="not a valid msgpack"):
        unpackb(packb({"a": 1})[:-1])  # truncated
    with pytest.raises(WireError, match=r"field 'x.y'.*bytes do not match"):
        unpackb(msgpack.packb({"x": {"y": {"dtype": "float32", "shape": [2], "data": b"\0" * 7}}}))
    with pytest.raises(WireError, match="unknown dtype"):
        unpackb(msgpack.packb({"x": {"dtype": "object", "shape": [1], "data": b"\0" * 8}}))
    deep: object = 1
    for _ in range(40):
        deep = [deep]
    with pytest.raises(WireError, match="nested deeper"):
        unpackb(msgpack.packb(deep))
    with pytest.raises(WireError, match="not supported"):
        packb({"o": np.array([object()], dtype=object)})
    # a map that merely has the three keys but non-bytes data stays a plain map
    plain = {"dtype": "float32", "shape": [1], "data": "text"}
    assert unpackb(msgpack.packb(plain)) == plain
