"""The HTTP API's request bodies: decoding (JSON or msgpack) and validation against the served
policy. Their OpenAPI description is written in `openapi`; the /act response is
`structrl.api.ActResult`.

Every check raises `RequestError` with the dotted path of the offending field, so a client sees
e.g. `observation.state: expected 25 values per row, got 24`. Validation is complete before any
side effect: a request that fails here writes nothing.

Arrays arrive as nested JSON lists, or in msgpack as {"dtype", "shape", "data"} maps (raw
little-endian buffers, see `structrl.wire`). Float fields accept float16/32/64 buffers (JSON
also accepts integers); integer fields accept integer buffers; booleans accept bool buffers or
JSON true/false. Floats must be finite.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from structrl.api import FLOAT32_MAX, ErrorBody
from structrl.transitions import image_field, pack_prompts, prompt_bytes
from structrl.wire import WireError, unpackb

JSON = "application/json"
MSGPACK = "application/msgpack"
MSGPACK_TYPES = (MSGPACK, "application/x-msgpack")


class RequestError(Exception):
    """A client mistake: HTTP `status` with a message naming `field`."""

    def __init__(self, status: int, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.status = status
        self.field = field
        self.message = message

    def body(self) -> dict:
        return ErrorBody(str(self), self.field).to_payload()


def invalid(field: str, message: str) -> RequestError:
    return RequestError(422, field, message)


# ---------------------------------------------------------------------------- bodies
def media_type(content_type: str | None) -> str:
    """JSON or MSGPACK for a Content-Type header (parameters ignored); 415 for anything else."""
    base = (content_type or JSON).split(";")[0].strip().lower()
    if base in ("", JSON):
        return JSON
    if base in MSGPACK_TYPES:
        return MSGPACK
    raise RequestError(415, "Content-Type", f"unsupported media type {base!r}; send {JSON} or {MSGPACK}")


def decode_body(raw: bytes, kind: str) -> dict:
    """The request's top-level map; 400 for bytes that are not one JSON / msgpack object."""
    try:
        obj = json.loads(raw) if kind == JSON else unpackb(raw)
    except RecursionError:
        raise RequestError(400, "body", "nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as e:  # json.JSONDecodeError and WireError are ValueErrors
        what = "JSON" if kind == JSON else "msgpack"
        field = getattr(e, "args", [""])[0].split(":")[0] if isinstance(e, WireError) else ""
        raise RequestError(400, field if field.startswith("field") else "body", f"malformed {what}: {e}") from None
    if not isinstance(obj, dict):
        raise RequestError(400, "body", f"expected an object at the top level, got {type(obj).__name__}")
    return obj


def check_fields(obj: dict, path: str, *, required: tuple[str, ...], optional: tuple[str, ...]) -> None:
    """Missing and unknown keys of a map, named with their full path."""
    prefix = f"{path}." if path else ""
    for name in required:
        if name not in obj or obj[name] is None:
            raise invalid(prefix + name, "field required")
    known = set(required) | set(optional)
    unknown = sorted(str(k) for k in obj if k not in known)
    if unknown:
        raise invalid(prefix + unknown[0], f"unknown field (allowed: {', '.join(sorted(known))})")


def as_map(value: object, field: str) -> dict:
    if not isinstance(value, dict):
        raise invalid(field, f"expected an object, got {type(value).__name__}")
    return value


_KINDS = {"float": "fc", "int": "iu", "bool": "b", "uint8": "u"}
# what a JSON / msgpack list may hold for each kind; integer kinds take integral floats (1.0), as
# JSON Schema's "integer" does
_LEAF_TYPES = {"float": (int, float), "int": (int, float), "bool": (bool,), "uint8": (int, float)}


def _leaf_types(value: list) -> set[type]:
    """The Python types of a (rectangular) nested list's leaves. numpy folds booleans into numbers
    and numbers past int64 into objects, so a list's dtype alone cannot tell what was sent."""
    if value and isinstance(value[0], list):
        return set().union(*(_leaf_types(v) for v in value))
    return set(map(type, value))


def _as_ints(value: list) -> list:
    """A nested list with its integral floats as ints (exactly: a float64 array would round
    integers past 2**53); ValueError for any other float."""
    out = []
    for v in value:
        if isinstance(v, list):
            out.append(_as_ints(v))
        elif isinstance(v, float):
            if not v.is_integer():  # also False for NaN and Inf
                raise ValueError(v)
            out.append(int(v))
        else:
            out.append(v)
    return out


def array(value: object, field: str, kind: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """`value` as an array of `kind` ("float" -> float32, "int" -> int64, "bool", "uint8") whose
    shape matches `shape` (None: any size); floats must be finite."""
    if isinstance(value, np.ndarray):
        arr = value
        ok = arr.dtype.kind in ("f" if kind == "float" else _KINDS[kind])
        if kind == "uint8":
            ok = arr.dtype == np.uint8
        if not ok:
            raise invalid(field, f"dtype {arr.dtype} is not allowed here (expected {kind})")
    else:
        if isinstance(value, str | bytes | dict) or value is None:
            raise invalid(field, f"expected an array of {kind}, got {type(value).__name__}")
        try:
            arr = np.array(value)
        except ValueError:
            raise invalid(field, "ragged or malformed nested list") from None
        if isinstance(value, list) and arr.dtype.kind in "biufO":
            leaves = _leaf_types(value)
            wrong = leaves - set(_LEAF_TYPES[kind])
            if wrong:
                got = "booleans" if bool in wrong else ", ".join(sorted(t.__name__ for t in wrong))
                raise invalid(field, f"expected {kind} values, got {got}")
            if float in leaves and kind in ("int", "uint8"):
                try:
                    arr = np.array(_as_ints(value))  # int64, or objects past it (refused below)
                except ValueError:
                    raise invalid(field, f"expected {kind} values, got non-integral numbers") from None
            if arr.dtype.kind == "O" and kind == "float":  # integers past int64: as floats
                try:
                    arr = np.array(value, dtype=np.float64)
                except OverflowError:
                    raise invalid(field, f"values must lie within float32's range (|x| <= {FLOAT32_MAX:.8g})") from None
        allowed = {"float": "fiu", "int": "iu", "bool": "b", "uint8": "iu"}[kind]
        if arr.dtype.kind not in allowed or (arr.size == 0 and arr.ndim != len(shape)):
            got = {"b": "booleans", "U": "strings", "O": "mixed or ragged values"}.get(arr.dtype.kind, str(arr.dtype))
            raise invalid(field, f"expected {kind} values, got {got}")
        if kind == "uint8" and arr.size and (arr.min() < 0 or arr.max() > 255):
            raise invalid(field, "uint8 values must lie in [0, 255]")
    fits = arr.ndim == len(shape) and all(w is None or g == w for g, w in zip(arr.shape, shape, strict=True))
    if not fits:
        want = "[" + ", ".join("N" if d is None else str(d) for d in shape) + "]"
        raise invalid(field, f"expected shape {want}, got {list(arr.shape)}")
    if kind == "float":
        if not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(arr))[0].tolist()
            raise invalid(field, f"values must be finite (NaN or Inf at index {bad})")
        if arr.dtype.itemsize > 4 and (np.abs(arr) > FLOAT32_MAX).any():  # would round to Inf or to the max
            raise invalid(field, f"values must lie within float32's range (|x| <= {FLOAT32_MAX:.8g})")
        return arr.astype(np.float32, copy=False)
    dtype = {"int": np.int64, "bool": np.bool_, "uint8": np.uint8}[kind]
    return arr.astype(dtype, copy=False)


def scalar_bool(value: object, field: str) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise invalid(field, f"expected true or false, got {type(value).__name__}")
    return bool(value)


def scalar_int(value: object, field: str, *, lo: int, hi: int) -> int:
    if isinstance(value, float) and value.is_integer():  # JSON Schema's integers include 1.0
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise invalid(field, f"expected an integer, got {type(value).__name__}")
    if not lo <= int(value) <= hi:
        raise invalid(field, f"must lie in [{lo}, {hi}], got {value}")
    return int(value)


# ---------------------------------------------------------------------------- the policy's shapes
@dataclass(frozen=True)
class PolicySpec:
    """What a request must match: the served policy's observation and action shapes."""

    obs_dim: int
    chunk_size: int
    action_dim: int
    use_rgb: bool
    image_size: int | None  # the side of the square images the policy reads; None when it reads none
    denoise_steps: int
    cameras: tuple[str, ...] = ()  # a VLA's named cameras (observation.images); () : "rgb" or none
    prompt_required: bool = False
    state_in_prompt: bool = False  # pi0.5: each row's prompt is checked with its own state
    # raises ValueError, saying why, for a prompt the model cannot encode with a state row [S] (raw
    # units; pi0.5 writes the state into its prompt, so its token count depends on it)
    check_prompt: Callable[[str, np.ndarray], None] | None = field(default=None, compare=False, repr=False)

    @property
    def rgb_shape(self) -> tuple[int, int, int]:
        return (self.image_size, self.image_size, 3)


MAX_SEED = 2**63 - 1
MAX_PROMPT_CHARS = 1000  # bounds tokenizer work per row; a model's token budget is checked after
MAX_IMAGE_SIDE = 2048  # a named camera's image side, in pixels, before the model resizes it


@dataclass
class ActRequest:
    state: np.ndarray  # [B, S] float32
    rgb: np.ndarray | None  # [B, H, W, 3] uint8
    explore: bool
    seed: int | None
    batched: bool  # whether the client sent a leading batch axis (the response mirrors it)
    images: dict[str, np.ndarray] | None = None  # camera -> [B, H, W, 3] uint8
    prompt: list[str] | None = None  # one per row

    @property
    def rows(self) -> int:
        return self.state.shape[0]


def _ndim(value: object) -> int:
    """Nesting depth of an array or nested list (following first elements)."""
    if isinstance(value, np.ndarray):
        return value.ndim
    depth = 0
    while isinstance(value, list):
        depth += 1
        value = value[0] if value else None
    return depth


def parse_observation(
    obj: object, field: str, spec: PolicySpec, *, rows: int | None = None, batched: bool | None = None
) -> tuple[dict, bool]:
    """{"state": [B, S] or [S], "rgb" | "images": ..., "prompt": ...} -> (arrays with a leading
    batch axis, "images" a map of them and "prompt" a list of B strings where the policy reads
    them; whether the client sent the axis). `rows` / `batched` pin the batch size and form
    where the caller knows them."""
    obs = as_map(obj, field)
    check_fields(obs, field, required=("state",), optional=("rgb", "images", "prompt", "instruction"))
    is_batched = _ndim(obs["state"]) >= 2
    if batched is not None and is_batched != batched:
        want = f"[N, {spec.obs_dim}] (one row per transition)" if batched else f"[{spec.obs_dim}]"
        raise invalid(f"{field}.state", f"expected shape {want}")
    lead = (rows,) if is_batched else ()
    out: dict = {"state": array(obs["state"], f"{field}.state", "float", (*lead, spec.obs_dim))}
    n = out["state"].shape[0] if is_batched else 1
    lead = (n,) if is_batched else ()
    if spec.cameras:
        if obs.get("rgb") is not None:
            raise invalid(f"{field}.rgb", f"this policy reads named cameras: send {field}.images "
                                          f"with {list(spec.cameras)}")  # fmt: skip
        if obs.get("images") is None:
            raise invalid(f"{field}.images", f"field required (the policy reads cameras {list(spec.cameras)})")
        images = as_map(obs["images"], f"{field}.images")
        check_fields(images, f"{field}.images", required=spec.cameras, optional=())
        out["images"] = {c: _image(images[c], f"{field}.images.{c}", lead) for c in spec.cameras}
    elif obs.get("images") is not None:
        raise invalid(f"{field}.images", "this policy reads no named cameras" + (f" (send {field}.rgb)" if spec.use_rgb
                                                                               else ""))  # fmt: skip
    elif spec.use_rgb:
        if obs.get("rgb") is None:
            raise invalid(f"{field}.rgb", "field required (the policy reads images)")
        out["rgb"] = array(obs["rgb"], f"{field}.rgb", "uint8", (*lead, *spec.rgb_shape))
    elif obs.get("rgb") is not None:
        raise invalid(f"{field}.rgb", "this policy reads no images")
    if not is_batched:
        out = {k: ({c: x[None] for c, x in v.items()} if isinstance(v, dict) else v[None]) for k, v in out.items()}
    prompt = _prompt(obs, field, spec, n)
    if prompt is not None:
        single = isinstance(obs["prompt"], str)
        for i, (p, state) in enumerate(zip(prompt, out["state"], strict=True)):
            if spec.check_prompt is not None and (i == 0 or not single or spec.state_in_prompt):
                try:
                    spec.check_prompt(p, state)
                except ValueError as e:
                    raise invalid(f"{field}.prompt" if single else f"{field}.prompt[{i}]", str(e)) from None
        out["prompt"] = prompt
    return out, is_batched


def _image(value: object, field: str, lead: tuple[int, ...]) -> np.ndarray:
    """A named camera's uint8 [(N,) H, W, 3] at any size up to MAX_IMAGE_SIDE: the model's one
    preprocessing function resizes it (keeping the aspect ratio) to its image size."""
    image = array(value, field, "uint8", (*lead, None, None, 3))
    h, w = image.shape[-3:-1]
    if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
        raise invalid(field, f"image sides must lie in [1, {MAX_IMAGE_SIDE}] pixels, got {h} x {w}")
    return image


def _prompt(obs: dict, field: str, spec: PolicySpec, rows: int) -> list[str] | None:
    """The observation's prompt as one string per row; None for a policy that reads none (which
    takes one string under either name and ignores it)."""
    if not spec.prompt_required:
        for name in ("prompt", "instruction"):
            value = obs.get(name)
            if value is not None and not isinstance(value, str):
                raise invalid(f"{field}.{name}", f"expected a string, got {type(value).__name__}")
            if value is not None and len(value) > MAX_PROMPT_CHARS:
                raise invalid(f"{field}.{name}", f"{len(value)} characters; at most {MAX_PROMPT_CHARS}")
        return None
    if obs.get("instruction") is not None:
        raise invalid(f"{field}.instruction", f"this policy reads {field}.prompt (instruction is its older name)")
    value, where = obs.get("prompt"), f"{field}.prompt"
    if value is None:
        raise invalid(where, "field required (the policy reads a task instruction)")
    if isinstance(value, str):
        prompts = [value] * rows
    elif isinstance(value, list):
        if len(value) != rows:
            raise invalid(where, f"expected one string, or a list of {rows} (one per row), got {len(value)}")
        prompts = value
    else:
        raise invalid(where, f"expected a string or a list of {rows} strings, got {type(value).__name__}")
    for i, p in enumerate(prompts):
        at = where if isinstance(value, str) else f"{where}[{i}]"
        if not isinstance(p, str):
            raise invalid(at, f"expected a string, got {type(p).__name__}")
        if not p.strip():
            raise invalid(at, "must not be empty")
        if len(p) > MAX_PROMPT_CHARS:
            raise invalid(at, f"{len(p)} characters; at most {MAX_PROMPT_CHARS}")
    return prompts


def parse_act(body: dict, spec: PolicySpec, *, max_rows: int) -> ActRequest:
    check_fields(body, "", required=("observation",), optional=("explore", "seed", "request_id"))
    obs, batched = parse_observation(body["observation"], "observation", spec)
    rows = obs["state"].shape[0]
    if not 1 <= rows <= max_rows:
        raise invalid("observation.state", f"{rows} rows; a request may carry 1 to {max_rows}")
    explore = scalar_bool(body["explore"], "explore") if body.get("explore") is not None else True
    seed = scalar_int(body["seed"], "seed", lo=0, hi=MAX_SEED) if body.get("seed") is not None else None
    request_id = body.get("request_id")
    if request_id is not None and (not isinstance(request_id, str) or len(request_id) > MAX_ID_LEN):
        raise invalid("request_id", f"expected a string of at most {MAX_ID_LEN} characters")
    return ActRequest(state=obs["state"], rgb=obs.get("rgb"), explore=explore, seed=seed, batched=batched,
                      images=obs.get("images"), prompt=obs.get("prompt"))  # fmt: skip


# ---------------------------------------------------------------------------- transitions
TRANSITION_REQUIRED = ("observation", "next_observation", "action", "rewards", "done")
TRANSITION_OPTIONAL = (
    "steps", "truncated", "latent", "latent_index", "intervention", "demo", "policy_version", "transition_id",
)  # fmt: skip
MAX_ID_LEN = 200


def parse_transitions(
    body: dict, spec: PolicySpec, *, max_rows: int
) -> tuple[dict[str, np.ndarray], list[str] | None, np.ndarray]:
    """Columnar chunk transitions (leading axis N) -> (replay fields, the client's ids or None,
    which rows also go to the demo buffer besides interventions).

    Stored fields: obs_state, next_obs_state [S]; for a policy with named cameras (a VLA) each
    camera's frames `obs_images/<camera>`, `next_obs_images/<camera>` (uint8 [H, W, 3] at the
    policy's image size) and the prompt (`structrl.transitions`: UTF-8 bytes, one per transition);
    obs_rgb, next_obs_rgb when the small policy reads its image; action [C, D] (env units, as
    executed); rewards [C]; steps (executed steps, 1..C); done, truncated, intervention,
    has_latent (bool); latent [C, D] and latent_index (the replay state, zeros when absent);
    policy_version (-1 when none, e.g. a human's chunk).

    Both observations are validated as /act validates one (`parse_observation`: cameras, dtypes,
    the prompt's length and vocabulary); the replay's fixed rows add that a camera's frames have
    the policy's image size, that a prompt fits `PROMPT_BYTES` and that o_{t+C} has o_t's prompt.
    """
    check_fields(body, "", required=TRANSITION_REQUIRED, optional=TRANSITION_OPTIONAL)
    obs, _ = parse_observation(body["observation"], "observation", spec, batched=True)
    n = obs["state"].shape[0]
    if not 1 <= n <= max_rows:
        raise invalid("observation.state", f"{n} transitions; a request may carry 1 to {max_rows}")
    nxt, _ = parse_observation(body["next_observation"], "next_observation", spec, rows=n, batched=True)
    c, d = spec.chunk_size, spec.action_dim
    out: dict[str, np.ndarray] = {"obs_state": obs["state"], "next_obs_state": nxt["state"]}
    if spec.cameras:
        out.update(_stored_frames(obs, nxt, spec))
        out.update(_stored_prompt(obs["prompt"], nxt["prompt"], body))
    elif spec.use_rgb:
        out["obs_rgb"], out["next_obs_rgb"] = obs["rgb"], nxt["rgb"]
    out["action"] = array(body["action"], "action", "float", (n, c, d))
    out["rewards"] = array(body["rewards"], "rewards", "float", (n, c))
    out["done"] = array(body["done"], "done", "bool", (n,))

    def optional(name: str, kind: str, shape: tuple, *, default) -> np.ndarray:
        if body.get(name) is None:
            return np.full(shape, default, dtype={"int": np.int64, "bool": np.bool_, "float": np.float32}[kind])
        return array(body[name], name, kind, shape)

    steps = optional("steps", "int", (n,), default=c)
    if ((steps < 1) | (steps > c)).any():
        raise invalid("steps", f"executed steps per chunk must lie in [1, {c}], got {steps.tolist()}")
    out["steps"] = steps.astype(np.int32)
    out["truncated"] = optional("truncated", "bool", (n,), default=False)
    out["intervention"] = optional("intervention", "bool", (n,), default=False)
    # not stored: routes rows (e.g. of the fastest successful episodes) to the demo buffer too
    demo = optional("demo", "bool", (n,), default=False)
    has_latent = body.get("latent") is not None
    if has_latent != (body.get("latent_index") is not None):
        field = "latent_index" if has_latent else "latent"
        raise invalid(field, "latent and latent_index go together")
    out["latent"] = optional("latent", "float", (n, c, d), default=0.0)
    index = optional("latent_index", "int", (n,), default=0)
    if ((index < 0) | (index >= spec.denoise_steps)).any():
        raise invalid("latent_index", f"must lie in [0, {spec.denoise_steps - 1}], got {index.tolist()}")
    out["latent_index"] = index
    out["has_latent"] = np.full((n,), has_latent, dtype=np.bool_)
    version = optional("policy_version", "int", (n,), default=-1)
    if (version < -1).any():
        raise invalid("policy_version", f"must be -1 (none) or a served version, got {version.tolist()}")
    out["policy_version"] = version
    ids = None
    if body.get("transition_id") is not None:
        ids = body["transition_id"]
        if not isinstance(ids, list) or len(ids) != n:
            raise invalid("transition_id", f"expected a list of {n} strings")
        for i, tid in enumerate(ids):
            if not isinstance(tid, str) or not 0 < len(tid) <= MAX_ID_LEN:
                raise invalid(f"transition_id[{i}]", f"expected a non-empty string of at most {MAX_ID_LEN} characters")
    return out, ids, demo


def _stored_frames(obs: dict, nxt: dict, spec: PolicySpec) -> dict[str, np.ndarray]:
    """Each camera's frames of o_t and o_{t+C} as replay fields; they must have the policy's image
    size (a replay row has one shape per field; /act takes any size and resizes it)."""
    out = {}
    for where, parsed, next_obs in (("observation", obs, False), ("next_observation", nxt, True)):
        for camera in spec.cameras:
            frames = parsed["images"][camera]
            if frames.shape[1:] != spec.rgb_shape:
                want, got = [len(frames), *spec.rgb_shape], list(frames.shape)
                raise invalid(
                    f"{where}.images.{camera}",
                    f"the replay stores frames at the policy's image size: expected shape {want}, got {got}",
                )
            out[image_field(camera, next_obs=next_obs)] = frames
    return out


def _stored_prompt(prompt: list[str], next_prompt: list[str], body: dict) -> dict[str, np.ndarray]:
    """The transitions' prompts as replay fields (one per transition: o_{t+C} must repeat o_t's)."""

    def at(where: str, i: int) -> str:
        return f"{where}.prompt" if isinstance(body[where].get("prompt"), str) else f"{where}.prompt[{i}]"

    for i, (p, q) in enumerate(zip(prompt, next_prompt, strict=True)):
        if q != p:
            raise invalid(at("next_observation", i), "must be the prompt of observation (one task per transition)")
        try:
            prompt_bytes(p)
        except ValueError as e:
            raise invalid(at("observation", i), str(e)) from None
    return pack_prompts(prompt)
