"""Numpy arrays over msgpack, with no pickle and no torch: shared by the services and the robot client.

An array travels as a map {"dtype": name, "shape": [..], "data": raw little-endian bytes}. The
dtype comes from a fixed whitelist, so decoding never builds object arrays or dtypes named by
the peer. `packb` / `unpackb` walk nested maps and lists: ndarrays become such maps on the way
out, and a map with exactly those three keys (and an allowed dtype) becomes an ndarray on the
way in.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name)
    for name in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")
}
# dtype -> its wire name and the little-endian dtype it travels as. Looked up by dtype object:
# numpy's `dtype.name` is a Python-level property, slow enough to show in a server's profile.
_NATIVE_NAMES: dict[np.dtype, str] = {d: n for n, d in DTYPES.items()}
_WIRE: dict[str, np.dtype] = {n: d.newbyteorder("<") if d.itemsize > 1 else d for n, d in DTYPES.items()}
ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
MAX_DEPTH = 16  # nesting a well-formed message never needs; guards the recursive walk


class WireError(ValueError):
    """Bytes that cannot be decoded, or values that cannot be encoded; the message names the field."""


def _dtype_name(dtype: np.dtype) -> str | None:
    name = _NATIVE_NAMES.get(dtype)
    if name is None and dtype.byteorder not in ("=", "|"):  # a non-native byte order: same type?
        name = _NATIVE_NAMES.get(dtype.newbyteorder("="))
    return name


def encode_array(name: str, value: np.ndarray) -> dict:
    """The wire map of one array (any shape, including 0-d and empty)."""
    arr = np.asarray(value)
    dtype_name = _dtype_name(arr.dtype)
    if dtype_name is None:
        raise WireError(f"field {name!r}: dtype {arr.dtype} is not supported (allowed: {', '.join(DTYPES)})")
    # Always little-endian on the wire, so a big-endian producer and a little-endian consumer agree.
    arr = arr.astype(_WIRE[dtype_name], order="C", copy=False)  # keeps 0-d arrays 0-d
    return {"dtype": dtype_name, "shape": list(arr.shape), "data": arr.tobytes()}


def decode_array(name: str, entry: object) -> np.ndarray:
    """The array of a wire map; WireError naming `name` when the map is malformed."""
    if not isinstance(entry, dict):
        raise WireError(f"field {name!r}: expected a map, got {type(entry).__name__}")
    missing = [k for k in ("dtype", "shape", "data") if k not in entry]
    if missing:
        raise WireError(f"field {name!r}: missing {missing}")
    dtype_name, shape, data = entry["dtype"], entry["shape"], entry["data"]
    dtype = DTYPES.get(dtype_name) if isinstance(dtype_name, str) else None
    if dtype is None:
        raise WireError(f"field {name!r}: unknown dtype {dtype_name!r} (allowed: {', '.join(DTYPES)})")
    # bool is an int subclass: reject it explicitly so `[True]` is not read as shape [1].
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise WireError(f"field {name!r}: shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"field {name!r}: data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(
            f"field {name!r}: {len(data)} bytes do not match shape {shape} of {dtype_name} ({expected} bytes)"
        )
    # A copy: frombuffer over `bytes` is read-only, which torch.from_numpy and in-place ops reject.
    return np.frombuffer(data, dtype=_WIRE[dtype_name]).reshape(shape).astype(dtype, copy=True)


def _is_array_map(obj: dict) -> bool:
    return obj.keys() == ARRAY_KEYS and isinstance(obj.get("data"), bytes)


def _encode(obj: object, path: str, depth: int) -> object:
    if depth > MAX_DEPTH:
        raise WireError(f"field {path!r}: nested deeper than {MAX_DEPTH}")
    if isinstance(obj, np.ndarray | np.generic):
        return encode_array(path, obj)
    if isinstance(obj, dict):
        return {k: _encode(v, f"{path}.{k}" if path else str(k), depth + 1) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_encode(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def _decode(obj: object, path: str, depth: int) -> object:
    if depth > MAX_DEPTH:
        raise WireError(f"field {path!r}: nested deeper than {MAX_DEPTH}")
    if isinstance(obj, dict):
        if _is_array_map(obj):
            return decode_array(path, obj)
        return {k: _decode(v, f"{path}.{k}" if path else str(k), depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def packb(obj: object) -> bytes:
    """msgpack bytes of a JSON-like structure whose leaves may be numpy arrays or scalars."""
    try:
        return msgpack.packb(_encode(obj, "", 0), use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        if isinstance(e, WireError):
            raise
        raise WireError(f"cannot be encoded as msgpack: {e}") from None


def unpackb(data: bytes | bytearray | memoryview) -> object:
    """Inverse of `packb`; WireError on bytes that are not one well-formed msgpack message."""
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, StackError, ...)
        raise WireError(f"not a valid msgpack message (truncated or corrupt?): {e}") from None
    return _decode(obj, "", 0)


def jsonable(obj):
    """The same structure with numpy arrays and scalars as JSON-encodable lists and numbers."""
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    return obj
