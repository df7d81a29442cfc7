"""openpi's websocket protocol on the inference server: robot loops written against openpi's
policy server (`openpi_client.WebsocketClientPolicy`, `ActionChunkBroker`) connect to `ws://host:port/`
unchanged.

The protocol, as openpi-client 0.1.2 speaks it: on connect the server sends one binary frame of
metadata (here: /v1/policy's description and the observation keys this policy reads); then every
binary frame the client sends is one observation and gets one binary frame back, lock-step.
Frames are msgpack with openpi's numpy encoding: an array is a map {"__ndarray__": true, "data":
raw bytes, "dtype": numpy's dtype string, "shape": [...]}, a numpy scalar {"__npgeneric__": true,
"data", "dtype"}. Nothing is unpickled, and only the numeric dtypes of `structrl.wire` (either
byte order) are accepted: object, void, complex and string dtypes are refused.

An observation frame uses openpi's keys (`observation/state`, `observation/image`, `prompt`)
or the nested `observation` of POST /act; for a policy with named cameras (a VLA), openpi's
`observation/image` is its first camera and `observation/wrist_image` its second (LIBERO's
pair; other cameras need the nested form), and `prompt` is required; `explore`, `seed` and `request_id` are optional as
there. It is validated by the same code as an /act body (`schema.parse_act`) and answered
through the same dynamic batcher, so websocket robots share model batches with each other and
with HTTP clients, and follow the same weight swaps. The reply is `ActResult.to_openpi_payload()`.

A bad frame is answered with a text frame, `ErrorBody` as JSON naming the field (openpi's client
raises it as `RuntimeError("Error in inference server: ...")`), and the connection stays open
for the next frame. A server fault is sent the same way and closes the connection with 1011,
as openpi's server does.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Awaitable, Callable

import msgpack
import numpy as np
from fastapi import WebSocket, WebSocketDisconnect

from services.inference.schema import ActRequest, PolicySpec, RequestError, check_fields, invalid, parse_act
from services.metrics import InferenceMetrics
from structrl.api import ActResult, ErrorBody
from structrl.wire import DTYPES, MAX_DEPTH

log = logging.getLogger("structrl.inference")

TRANSPORT = "websocket"
# openpi's observation keys -> the fields of an /act observation
OPENPI_KEYS = {"observation/state": "state", "observation/image": "rgb", "prompt": "instruction"}
WRIST = "observation/wrist_image"  # LIBERO's second camera: these policies read one
REQUEST_KEYS = ("explore", "seed", "request_id")
# an error's field in our names -> in the frame's openpi names
_OPENPI_FIELDS = {f"observation.{ours}": theirs for theirs, ours in OPENPI_KEYS.items()}

# numpy dtype strings ("<f4", ">i8", "|u1", ...) of the accepted dtypes, in either byte order
_DTYPES: dict[str, np.dtype] = {
    d.newbyteorder(order).str: d.newbyteorder(order) for d in DTYPES.values() for order in "<>"
}
_ARRAY_KEYS = frozenset((b"__ndarray__", b"data", b"dtype", b"shape"))
_SCALAR_KEYS = frozenset((b"__npgeneric__", b"data", b"dtype"))


# ---------------------------------------------------------------------------- msgpack-numpy
def _dtype(value: object, field: str) -> np.dtype:
    dtype = _DTYPES.get(value) if isinstance(value, str) else None
    if dtype is None:
        allowed = ", ".join(sorted({d.newbyteorder("<").str for d in DTYPES.values()}))
        raise RequestError(400, field, f"dtype {value!r} is not accepted (numeric dtypes only: {allowed})")
    return dtype


def _ndarray(obj: dict, field: str) -> np.ndarray:
    if obj.keys() != _ARRAY_KEYS:
        raise RequestError(400, field, "an __ndarray__ map has exactly the keys __ndarray__, data, dtype, shape")
    dtype, shape, data = _dtype(obj[b"dtype"], field), obj[b"shape"], obj[b"data"]
    if not isinstance(shape, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise RequestError(400, field, f"shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise RequestError(400, field, f"data must be bytes, got {type(data).__name__}")
    if len(data) != math.prod(shape) * dtype.itemsize:
        raise RequestError(400, field, f"{len(data)} bytes do not match shape {shape} of {dtype.str}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)  # read-only, as openpi decodes


def _npgeneric(obj: dict, field: str) -> np.generic:
    if obj.keys() != _SCALAR_KEYS:
        raise RequestError(400, field, "an __npgeneric__ map has exactly the keys __npgeneric__, data, dtype")
    dtype, data = _dtype(obj[b"dtype"], field), obj[b"data"]
    fits = {"b": (bool,), "i": (int,), "u": (int,), "f": (int, float)}[dtype.kind]
    if not isinstance(data, fits) or (isinstance(data, bool) and dtype.kind != "b"):
        raise RequestError(400, field, f"a {dtype.str} scalar cannot hold {data!r}")
    try:
        return dtype.type(data)
    except (OverflowError, ValueError):
        raise RequestError(400, field, f"a {dtype.str} scalar cannot hold {data!r}") from None


def _decode(obj: object, field: str, depth: int) -> object:
    if depth > MAX_DEPTH:
        raise RequestError(400, field or "body", f"nested deeper than {MAX_DEPTH}")
    if isinstance(obj, dict):
        if b"__ndarray__" in obj:
            return _ndarray(obj, field or "body")
        if b"__npgeneric__" in obj:
            return _npgeneric(obj, field or "body")
        out = {}
        for key, value in obj.items():
            if not isinstance(key, str):
                raise RequestError(400, field or "body", f"map keys must be strings, got {key!r}")
            out[key] = _decode(value, f"{field}.{key}" if field else key, depth + 1)
        return out
    if isinstance(obj, list):
        return [_decode(v, f"{field}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def decode_frame(data: bytes) -> dict:
    """One openpi msgpack-numpy frame as a map of numpy arrays and plain values; RequestError
    (400) naming the field for anything else."""
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, StackError, ...)
        raise RequestError(400, "body", f"malformed msgpack: {e}") from None
    obj = _decode(obj, "", 0)
    if not isinstance(obj, dict):
        raise RequestError(400, "body", f"expected a map at the top level, got {type(obj).__name__}")
    return obj


def _pack_numpy(obj: object) -> object:
    if isinstance(obj, np.ndarray | np.generic):
        if obj.dtype.kind in "VOc":
            raise TypeError(f"dtype {obj.dtype} is not sent")
        if isinstance(obj, np.generic):
            return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(obj: object) -> bytes:
    """A frame in openpi's msgpack-numpy encoding (what `openpi_client.msgpack_numpy.unpackb` reads)."""
    return msgpack.packb(obj, default=_pack_numpy, use_bin_type=True)


# ---------------------------------------------------------------------------- frames -> requests
def _in_openpi_names(e: RequestError) -> RequestError:
    for ours, theirs in _OPENPI_FIELDS.items():
        if e.field == ours or e.field.startswith(ours + "."):
            return RequestError(e.status, theirs + e.field[len(ours) :], e.message)
    return e


def parse_frame(frame: dict, spec: PolicySpec, *, max_rows: int) -> tuple[ActRequest, str | None]:
    """An observation frame -> (the request, its request_id), validated as an /act body is;
    errors name the field as the frame did."""
    if "observation" in frame:  # the nested names of POST /act
        return parse_act(frame, spec, max_rows=max_rows), frame.get("request_id")
    if spec.cameras:
        return _parse_camera_frame(frame, spec, max_rows=max_rows), frame.get("request_id")
    optional = (*(k for k in OPENPI_KEYS if k != "observation/state"), WRIST, *REQUEST_KEYS)
    check_fields(frame, "", required=("observation/state",), optional=optional)
    if frame.get(WRIST) is not None:
        raise invalid(WRIST, "this policy reads one camera, observation/image")
    body = {"observation": {ours: frame[theirs] for theirs, ours in OPENPI_KEYS.items() if theirs in frame}}
    body |= {k: frame[k] for k in REQUEST_KEYS if k in frame}
    try:
        return parse_act(body, spec, max_rows=max_rows), frame.get("request_id")
    except RequestError as e:
        raise _in_openpi_names(e) from None


def _camera_keys(spec: PolicySpec) -> dict[str, str]:
    """openpi's image keys -> a named-camera policy's cameras (the first two, in its order)."""
    return dict(zip(("observation/image", WRIST), spec.cameras, strict=False))


def _parse_camera_frame(frame: dict, spec: PolicySpec, *, max_rows: int) -> ActRequest:
    cameras = _camera_keys(spec)
    if len(spec.cameras) > len(cameras):
        raise invalid("observation", f"this policy reads cameras {list(spec.cameras)}: send the nested "
                                     "observation of POST /act (observation.images)")  # fmt: skip
    check_fields(frame, "", required=("observation/state", *cameras, "prompt"), optional=REQUEST_KEYS)
    obs = {"state": frame["observation/state"], "images": {ours: frame[theirs] for theirs, ours in cameras.items()},
           "prompt": frame["prompt"]}  # fmt: skip
    body = {"observation": obs} | {k: frame[k] for k in REQUEST_KEYS if k in frame}
    names = {f"observation.images.{ours}": theirs for theirs, ours in cameras.items()}
    names |= {"observation.state": "observation/state", "observation.prompt": "prompt"}
    try:
        return parse_act(body, spec, max_rows=max_rows)
    except RequestError as e:
        for ours, theirs in names.items():
            if e.field == ours or e.field.startswith((ours + ".", ours + "[")):
                raise RequestError(e.status, theirs + e.field[len(ours) :], e.message) from None
        raise


def metadata(description: dict, spec: PolicySpec) -> dict:
    """The frame sent on connect: /v1/policy's description and the keys an observation frame takes."""
    keys = {"observation/state": {"shape": [spec.obs_dim], "dtype": "float32", "required": True}}
    if spec.use_rgb:
        keys["observation/image"] = {"shape": list(spec.rgb_shape), "dtype": "uint8", "required": True}
    keys["prompt"] = {"dtype": "str", "required": spec.prompt_required}
    if spec.cameras:
        cameras = _camera_keys(spec)
        if len(spec.cameras) > len(cameras):  # only the nested form of POST /act names them all
            keys = {"observation": {"dtype": "map", "required": True, "fields": ["state", "images", "prompt"],
                                    "cameras": list(spec.cameras), "image_shape": list(spec.rgb_shape)}}  # fmt: skip
        else:
            # any size: the model resizes to its image size, keeping the aspect ratio
            image = {"shape": [None, None, 3], "dtype": "uint8", "required": True, "resized_to": list(spec.rgb_shape)}
            keys = {"observation/state": keys["observation/state"], **{k: image | {"camera": c}
                    for k, c in cameras.items()}, "prompt": keys["prompt"]}  # fmt: skip
    return description | {"observation_keys": keys, "transport": TRANSPORT}


# ---------------------------------------------------------------------------- the endpoint
Act = Callable[..., Awaitable[ActResult]]  # (request, *, request_id, t0) -> the answer


class OpenpiEndpoint:
    """The websocket route at `/`: metadata on connect, then one reply per observation frame."""

    def __init__(
        self, *, act: Act, describe: Callable[[], dict], spec: PolicySpec, metrics: InferenceMetrics,
        max_rows: int, max_frame_bytes: int,
    ) -> None:  # fmt: skip
        self.act = act
        self.describe = describe
        self.spec = spec
        self.metrics = metrics
        self.max_rows = max_rows
        self.max_frame_bytes = max_frame_bytes

    async def __call__(self, websocket: WebSocket) -> None:
        await websocket.accept()
        self.metrics.websocket_connections.inc()
        try:
            await websocket.send_bytes(encode(metadata(self.describe(), self.spec)))
            prev_total_ms = None
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                t0 = time.perf_counter()
                reply, status = await self._answer(message, t0, prev_total_ms)
                if isinstance(reply, str):
                    await websocket.send_text(reply)
                else:
                    await websocket.send_bytes(reply)
                prev_total_ms = 1e3 * (time.perf_counter() - t0)
                self.metrics.act_requests.labels(TRANSPORT, status).inc()
                self.metrics.act_seconds.labels(TRANSPORT).observe(prev_total_ms / 1e3)
                if status == "500":
                    await websocket.close(code=1011)
                    return
        except WebSocketDisconnect:
            return
        finally:
            self.metrics.websocket_connections.dec()

    async def _answer(self, message: dict, t0: float, prev_total_ms: float | None) -> tuple[bytes | str, str]:
        """(the reply frame: bytes, or a text frame with the error, and its status as HTTP would give it)."""
        try:
            data = message.get("bytes")
            if data is None:
                raise RequestError(400, "body", "expected a binary msgpack frame, got a text frame")
            if len(data) > self.max_frame_bytes:
                raise RequestError(413, "body", f"{len(data)} bytes exceed the limit of {self.max_frame_bytes}")
            req, request_id = parse_frame(decode_frame(data), self.spec, max_rows=self.max_rows)
            result = await self.act(req, request_id=request_id, t0=t0)
        except RequestError as e:
            return ErrorBody(str(e), e.field).to_text(), str(e.status)
        except Exception as e:  # a server fault: reported, and this connection closed (1011)
            log.exception("websocket request failed")
            return ErrorBody(f"server error: {type(e).__name__}").to_text(), "500"
        timing = result.server_timing
        timing["infer_ms"] = timing["queue_ms"] + timing["model_ms"]
        if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
        return encode(result.to_openpi_payload()), "200"
