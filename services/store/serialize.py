"""Serialisation for everything that crosses a process boundary: never pickle.

Three formats, all safe to decode from an untrusted peer:
- `pack_arrays` / `unpack_arrays`: a msgpack map of named numpy arrays, each stored as
  (dtype name, shape, raw little-endian bytes), plus a JSON-like `meta` map. Used for rollout
  batches (numpy on both sides, no torch needed by a robot client); `pack_rows` packs one such
  message per row of a batch.
- `RecordLayout`: fixed-size binary records, every field at a fixed byte offset (little-endian,
  C order), for the replay ring: n rows are n * record_bytes bytes, packed and unpacked with one
  numpy structured-array copy per field and no per-row work.
- `pack_tensors` / `unpack_tensors`: safetensors bytes for torch weight dicts.

Wire layout of `pack_arrays` (format 1):
  {"format": 1, "meta": {...}, "arrays": {name: {"dtype": "float32", "shape": [..], "data": b".."}}}
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import msgpack
import numpy as np

from structrl.wire import DTYPES, WireError, decode_array, encode_array

if TYPE_CHECKING:  # torch is imported where tensors are packed, so array-only users stay light
    import torch

FORMAT = 1

# One error type for the stores and the HTTP wire: both decode with `structrl.wire`.
SerializationError = WireError


def _encode_named(arrays: Mapping[str, np.ndarray]) -> dict[str, dict]:
    encoded: dict[str, dict] = {}
    for name, value in arrays.items():
        if not isinstance(name, str):
            raise SerializationError(f"array names must be str, got {name!r}")
        encoded[name] = encode_array(name, value)
    return encoded


def _message(encoded: dict[str, dict], meta: dict) -> dict:
    """The format-1 map around encoded arrays (see the module docstring)."""
    return {"format": FORMAT, "meta": meta, "arrays": encoded}


def pack_arrays(arrays: Mapping[str, np.ndarray], meta: dict | None = None) -> bytes:
    """Encode named numpy arrays (any shape, including 0-d and empty) and a msgpack-able `meta`."""
    encoded = _encode_named(arrays)
    if meta is not None and not isinstance(meta, dict):
        raise SerializationError(f"meta must be a dict or None, got {type(meta).__name__}")
    try:
        return msgpack.packb(_message(encoded, meta or {}), use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        raise SerializationError(f"meta cannot be encoded as msgpack: {e}") from None


def pack_rows(arrays: Mapping[str, np.ndarray]) -> list[bytes]:
    """`pack_arrays({name: a[i]})` for every row i of arrays sharing a leading axis, byte for
    byte, converting each array to its wire layout once instead of once per row (a replay
    write of a 512-transition batch packs 512 records)."""
    columns: list[tuple[str, str, list[int], bytes, int]] = []
    n: int | None = None
    for name, whole in _encode_named(arrays).items():
        if not whole["shape"]:
            raise SerializationError(f"field {name!r}: a 0-d array has no rows")
        rows = whole["shape"][0]
        if n is not None and rows != n:
            raise SerializationError(f"field {name!r}: {rows} rows, but the other arrays have {n}")
        n = rows
        columns.append((name, whole["dtype"], whole["shape"][1:], whole["data"], len(whole["data"]) // max(rows, 1)))
    packer = msgpack.Packer(use_bin_type=True)
    return [
        packer.pack(_message({name: {"dtype": dtype, "shape": list(shape), "data": data[i * size : (i + 1) * size]}
                              for name, dtype, shape, data, size in columns}, {}))
        for i in range(n or 0)
    ]  # fmt: skip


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
    return {name: decode_array(name, entry) for name, entry in arrays.items()}, meta


# field -> (dtype name, per-row shape): what one row of a record holds
Schema = dict[str, tuple[str, tuple[int, ...]]]


@dataclass(frozen=True)
class RecordLayout:
    """Fixed-size records of the fields of `schema`, in name order, packed without padding.

    Row i of a batch is bytes [i * record_bytes, (i + 1) * record_bytes) of the packed data;
    field f of a row sits at `offsets[f]` as little-endian C-order values of its dtype. A layout
    whose fields hold no bytes still takes one byte per row, so every row has an address.
    """

    schema: Schema
    names: tuple[str, ...] = field(init=False)
    dtype: np.dtype = field(init=False, repr=False)

    def __post_init__(self) -> None:
        names = tuple(sorted(self.schema))
        formats, offsets, offset = [], [], 0
        for name in names:
            dtype_name, shape = self.schema[name]
            if dtype_name not in DTYPES:
                raise SerializationError(f"field {name!r}: dtype {dtype_name} is not supported")
            wire = DTYPES[dtype_name].newbyteorder("<") if DTYPES[dtype_name].itemsize > 1 else DTYPES[dtype_name]
            formats.append((wire, tuple(shape)))
            offsets.append(offset)
            offset += wire.itemsize * int(np.prod(shape, dtype=np.int64))
        dtype = np.dtype({"names": list(names), "formats": formats, "offsets": offsets, "itemsize": max(offset, 1)})
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "dtype", dtype)

    @property
    def record_bytes(self) -> int:
        return self.dtype.itemsize

    def pack(self, arrays: Mapping[str, np.ndarray]) -> bytes:
        """The records of `arrays` (every field of the schema, leading axis = rows) as one bytes object."""
        n = None
        for name in self.names:
            a = arrays[name]
            if a.shape[1:] != self.schema[name][1] or (n is not None and a.shape[0] != n):
                raise SerializationError(f"field {name!r}: shape {list(a.shape)} does not fit the layout")
            n = a.shape[0]
        rows = np.zeros(n or 0, self.dtype)
        for name in self.names:
            rows[name] = arrays[name]
        return rows.tobytes()

    def unpack(self, data: bytes | bytearray | memoryview, rows: int) -> dict[str, np.ndarray]:
        """Native-endian, contiguous, writable arrays [rows, ...] of `rows` packed records."""
        if len(data) != rows * self.record_bytes:
            raise SerializationError(
                f"{len(data)} bytes are not {rows} records of {self.record_bytes} bytes (truncated or corrupt?)"
            )
        return self.columns(np.frombuffer(data, self.dtype, count=rows))

    def columns(self, records: np.ndarray) -> dict[str, np.ndarray]:
        """The fields of a structured array of this layout's records, as native-endian, contiguous,
        writable arrays (one copy per field: no work per record)."""
        return {name: records[name].astype(DTYPES[self.schema[name][0]], order="C") for name in self.names}


def pack_tensors(tensors: Mapping[str, torch.Tensor]) -> bytes:
    """Encode a torch tensor dict as safetensors bytes (moved to CPU, made contiguous)."""
    import torch
    from safetensors.torch import save as st_save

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
    from safetensors.torch import load as st_load

    try:
        return st_load(bytes(data))
    except Exception as e:  # safetensors raises its own error types for corrupt input
        raise SerializationError(f"not valid safetensors bytes: {e}") from None
