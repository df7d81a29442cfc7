"""Serialisation for everything that crosses a process boundary: never pickle.

Two formats, both safe to decode from an untrusted peer:
- `pack_arrays` / `unpack_arrays`: a msgpack map of named numpy arrays, each stored as
  (dtype name, shape, raw little-endian bytes), plus a JSON-like `meta` map. Used for rollout
  batches and replay records (numpy on both sides, no torch needed by a robot client).
- `pack_tensors` / `unpack_tensors`: safetensors bytes for torch weight dicts.

Wire layout of `pack_arrays` (format 1):
  {"format": 1, "meta": {...}, "arrays": {name: {"dtype": "float32", "shape": [..], "data": b".."}}}
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import msgpack
import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

FORMAT = 1

# A fixed whitelist: decoding never builds object arrays or dtypes named by the peer.
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name)
    for name in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")
}


class SerializationError(ValueError):
    """Bytes that cannot be decoded, or values that cannot be encoded; the message names the field."""


def _wire_dtype(dtype: np.dtype) -> np.dtype:
    # Always little-endian on the wire, so a big-endian producer and a little-endian consumer agree.
    return dtype.newbyteorder("<") if dtype.itemsize > 1 else dtype


def pack_arrays(arrays: Mapping[str, np.ndarray], meta: dict | None = None) -> bytes:
    """Encode named numpy arrays (any shape, including 0-d and empty) and a msgpack-able `meta`."""
    encoded: dict[str, dict] = {}
    for name, value in arrays.items():
        if not isinstance(name, str):
            raise SerializationError(f"array names must be str, got {name!r}")
        arr = np.asarray(value)
        dtype = DTYPES.get(arr.dtype.name)
        if dtype is None:
            raise SerializationError(
                f"field {name!r}: dtype {arr.dtype} is not supported (allowed: {', '.join(DTYPES)})"
            )
        arr = arr.astype(_wire_dtype(dtype), order="C", copy=False)  # keeps 0-d arrays 0-d
        encoded[name] = {"dtype": dtype.name, "shape": list(arr.shape), "data": arr.tobytes()}
    if meta is not None and not isinstance(meta, dict):
        raise SerializationError(f"meta must be a dict or None, got {type(meta).__name__}")
    try:
        return msgpack.packb({"format": FORMAT, "meta": meta or {}, "arrays": encoded}, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        raise SerializationError(f"meta cannot be encoded as msgpack: {e}") from None


def _decode_array(name: str, entry: object) -> np.ndarray:
    if not isinstance(entry, dict):
        raise SerializationError(f"field {name!r}: expected a map, got {type(entry).__name__}")
    missing = [k for k in ("dtype", "shape", "data") if k not in entry]
    if missing:
        raise SerializationError(f"field {name!r}: missing {missing}")
    dtype_name, shape, data = entry["dtype"], entry["shape"], entry["data"]
    dtype = DTYPES.get(dtype_name) if isinstance(dtype_name, str) else None
    if dtype is None:
        raise SerializationError(f"field {name!r}: unknown dtype {dtype_name!r} (allowed: {', '.join(DTYPES)})")
    # bool is an int subclass: reject it explicitly so `[True]` is not read as shape [1].
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise SerializationError(f"field {name!r}: shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise SerializationError(f"field {name!r}: data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise SerializationError(
            f"field {name!r}: {len(data)} bytes do not match shape {shape} of {dtype.name} ({expected} bytes)"
        )
    # A copy: frombuffer over `bytes` is read-only, which torch.from_numpy and in-place ops reject.
    wire = np.frombuffer(data, dtype=_wire_dtype(dtype)).reshape(shape)
    return wire.astype(dtype, copy=True)


def unpack_arrays(data: bytes) -> tuple[dict[str, np.ndarray], dict]:
    """Decode `pack_arrays` output into (arrays, meta); raise SerializationError on malformed input."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise SerializationError(f"expected bytes, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, StackError, ...)
        raise SerializationError(f"not a valid msgpack message (truncated or corrupt?): {e}") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise SerializationError(f"not a packed array message of format {FORMAT} (got {got!r})")
    arrays, meta = obj.get("arrays"), obj.get("meta")
    if not isinstance(arrays, dict):
        raise SerializationError(f"field 'arrays' must be a map, got {type(arrays).__name__}")
    if not isinstance(meta, dict):
        raise SerializationError(f"field 'meta' must be a map, got {type(meta).__name__}")
    return {name: _decode_array(name, entry) for name, entry in arrays.items()}, meta


def pack_tensors(tensors: Mapping[str, torch.Tensor]) -> bytes:
    """Encode a torch tensor dict as safetensors bytes (moved to CPU, made contiguous)."""
    out: dict[str, torch.Tensor] = {}
    seen: set[tuple[int, int]] = set()
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise SerializationError(f"field {name!r}: expected a torch.Tensor, got {type(t).__name__}")
        t = t.detach().cpu().contiguous()
        # safetensors refuses tensors sharing storage (tied weights); give repeats their own copy.
        storage = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
        if storage in seen and t.numel() > 0:
            t = t.clone()
        seen.add(storage)
        out[name] = t
    try:
        return st_save(out)
    except Exception as e:  # safetensors raises its own error types
        raise SerializationError(f"tensors cannot be encoded as safetensors: {e}") from None


def unpack_tensors(data: bytes) -> dict[str, torch.Tensor]:
    """Decode safetensors bytes into a dict of CPU tensors; raise SerializationError if corrupt."""
    try:
        return st_load(bytes(data))
    except Exception as e:  # safetensors raises its own error types for corrupt input
        raise SerializationError(f"not valid safetensors bytes: {e}") from None
