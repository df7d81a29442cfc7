"""A robot-side client for the inference server: numpy, msgpack and httpx only (no torch, Ray or
ManiSkill), so it installs on a robot's computer next to its drivers.

    client = PolicyClient("http://127.0.0.1:8000", token=os.environ.get("STRUCTRL_API_TOKEN"))
    out = client.act(obs_state, explore=True)          # out.action: [C, D] chunk to execute
    out = client.act(obs_state, images={"base": frame}, prompt="push the cube")  # pi0 / pi0.5
    client.send_transitions({...})                     # columnar chunk transitions, see the API

`AsyncPolicyClient` has the same methods as coroutines. Requests travel as msgpack with raw
array buffers (JSON with wire="json"). Connection failures, timeouts and 502/503/504 are retried
with exponential backoff; other errors raise `PolicyServerError` naming the server's field at
once. Transitions get a random id each unless the caller supplies `transition_id`, so a retried
batch is ingested once.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass

import httpx
import numpy as np

from structrl.api import ActResult  # the /act answer, described in one place
from structrl.backoff import Backoff
from structrl.wire import jsonable, packb, unpackb

RETRY_STATUSES = frozenset((502, 503, 504))


def _retry_backoff(backoff: float | Backoff, retries: int) -> Backoff:
    """A fresh schedule for one request's retries: a float is the first wait (> 0), doubled after
    each retry (uncapped within `retries`); a `Backoff` gives its own first wait and cap."""
    if isinstance(backoff, Backoff):
        return Backoff(first_s=backoff.first_s, max_s=backoff.max_s)
    return Backoff(first_s=backoff, max_s=backoff * 2 ** max(retries - 1, 0))


class PolicyServerError(RuntimeError):
    """The server refused a request (4xx) or failed (5xx after the retries)."""

    def __init__(self, status: int, detail: str, field: str = "") -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail
        self.field = field


class _Codec:
    """Request building and response parsing shared by the sync and async clients."""

    def __init__(self, url: str, *, token: str | None, wire: str) -> None:
        if wire not in ("msgpack", "json"):
            raise ValueError(f"wire must be 'msgpack' or 'json', got {wire!r}")
        self.base = url.rstrip("/")
        self.wire = wire
        self.headers = {"Accept": "application/msgpack" if wire == "msgpack" else "application/json"}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"

    def encode(self, body: dict) -> tuple[bytes, dict]:
        if self.wire == "msgpack":
            return packb(body), {**self.headers, "Content-Type": "application/msgpack"}
        return json.dumps(jsonable(body)).encode(), {**self.headers, "Content-Type": "application/json"}

    @staticmethod
    def decode(response: httpx.Response) -> dict:
        kind = response.headers.get("content-type", "")
        try:
            data = unpackb(response.content) if "msgpack" in kind else response.json()
        except ValueError:  # a proxy's or a crashed handler's plain-text body
            data = {"detail": response.text[:500]}
        if response.status_code >= 400:
            detail = data.get("detail", response.text) if isinstance(data, dict) else response.text
            field = data.get("field", "") if isinstance(data, dict) else ""
            raise PolicyServerError(response.status_code, str(detail), field)
        return data

    @staticmethod
    def act_body(
        state, rgb, *, explore: bool, seed: int | None, instruction: str | None,
        images: dict[str, np.ndarray] | None = None, prompt: str | list[str] | None = None,
    ) -> dict:  # fmt: skip
        """The /act body. `images` maps a camera name to its frame ([H, W, 3] uint8, or [B, H, W, 3]
        with a [B, S] state) and travels as `observation.images.<camera>`; `prompt` (one string, or
        one per row) as `observation.prompt`. Images keep their dtype: the server names a wrong one
        rather than the client casting a float frame to zeros."""
        obs: dict = {"state": np.asarray(state, np.float32)}
        if rgb is not None:
            obs["rgb"] = np.asarray(rgb, np.uint8)
        if images is not None:
            if not isinstance(images, dict):
                raise TypeError(f"images must map a camera name to its frame, got {type(images).__name__}")
            obs["images"] = {str(camera): np.asarray(frame) for camera, frame in images.items()}
        if prompt is not None:
            obs["prompt"] = prompt if isinstance(prompt, str) else [str(p) for p in prompt]
        if instruction is not None:
            obs["instruction"] = instruction
        body: dict = {"observation": obs, "explore": explore}
        if seed is not None:
            body["seed"] = int(seed)
        return body

    @staticmethod
    def transitions_body(batch: dict) -> dict:
        body = dict(batch)
        n = len(np.asarray(body["action"]))
        if body.get("transition_id") is None:
            body["transition_id"] = [uuid.uuid4().hex for _ in range(n)]
        return body


@dataclass
class ChunkTransition:
    """One executed chunk as a robot records it, for `transitions_batch` / `send_transitions`.

    obs / next_obs are state vectors [S]; action [C, D] is what was executed (env units, a
    human's steps included); rewards [C] per step (0 after `steps`); latent and latent_index
    come from the /act answer the chunk started from. A pi0 / pi0.5 policy also reads `images`
    and `next_images` (camera -> uint8 [H, W, 3] at the policy's image size, `policy()["cameras"]`
    and `["image_size"]`) and the chunk's `prompt`.
    """

    obs: np.ndarray
    next_obs: np.ndarray
    action: np.ndarray
    rewards: np.ndarray
    steps: int
    done: bool  # terminated (success or failure), not a time limit
    truncated: bool
    latent: np.ndarray
    latent_index: int
    policy_version: int
    transition_id: str
    intervention: bool = False
    demo: bool = False  # also keep in the demo buffer (e.g. one of the fastest successful episodes)
    images: dict[str, np.ndarray] | None = None  # a VLA's frames of obs by camera
    next_images: dict[str, np.ndarray] | None = None  # ... and of next_obs
    prompt: str | None = None  # a VLA's task instruction (the same for obs and next_obs)


def transitions_batch(rows: list[ChunkTransition]) -> dict:
    """The columnar body POST /transitions takes, from a list of chunk transitions (with a VLA's
    frames and prompt as `observation.images.<camera>` and `observation.prompt`, and likewise
    for next_observation, when the rows carry them: all of them, or none)."""
    col = lambda name, dtype: np.asarray([getattr(r, name) for r in rows], dtype=dtype)  # noqa: E731
    obs, nxt = {"state": col("obs", np.float32)}, {"state": col("next_obs", np.float32)}
    images, next_images, prompt = (_optional_column(rows, name) for name in ("images", "next_images", "prompt"))
    if images is not None:
        obs["images"] = {c: np.stack([np.asarray(x[c]) for x in images]) for c in images[0]}
    if next_images is not None:
        nxt["images"] = {c: np.stack([np.asarray(x[c]) for x in next_images]) for c in next_images[0]}
    if prompt is not None:
        obs["prompt"] = nxt["prompt"] = prompt
    return {
        "observation": obs, "next_observation": nxt,
        "action": col("action", np.float32), "rewards": col("rewards", np.float32), "steps": col("steps", np.int64),
        "done": col("done", bool), "truncated": col("truncated", bool), "latent": col("latent", np.float32),
        "latent_index": col("latent_index", np.int64), "intervention": col("intervention", bool),
        "demo": col("demo", bool), "policy_version": col("policy_version", np.int64),
        "transition_id": [r.transition_id for r in rows],
    }  # fmt: skip


def _optional_column(rows: list[ChunkTransition], name: str) -> list | None:
    """The rows' values of an optional field; None when no row has it, ValueError when some lack it."""
    values = [getattr(r, name) for r in rows]
    given = sum(v is not None for v in values)
    if given == 0:
        return None
    if given < len(values):
        raise ValueError(f"ChunkTransition.{name}: {given} of {len(values)} rows have it (all or none)")
    return values


class PolicyClient:
    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout: float = 10.0,
        retries: int = 3,
        backoff: float | Backoff = 0.1,
        wire: str = "msgpack",
    ) -> None:
        self._codec = _Codec(url, token=token, wire=wire)
        self.retries = retries
        self.backoff = backoff
        _retry_backoff(backoff, retries)  # a bad schedule fails here, not at the first retry
        self._http = httpx.Client(timeout=timeout)

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(self, method: str, path: str, body: dict | None = None) -> dict:
        content, headers = self._codec.encode(body) if body is not None else (None, self._codec.headers)
        backoff = _retry_backoff(self.backoff, self.retries)
        for attempt in range(self.retries + 1):
            try:
                response = self._http.request(method, self._codec.base + path, content=content, headers=headers)
                if response.status_code not in RETRY_STATUSES or attempt == self.retries:
                    return self._codec.decode(response)
            except httpx.TransportError:
                if attempt == self.retries:
                    raise
            backoff.sleep()
        raise AssertionError("unreachable")

    def act(
        self, state, rgb=None, *, explore: bool = True, seed: int | None = None, instruction=None,
        images: dict[str, np.ndarray] | None = None, prompt: str | list[str] | None = None,
    ) -> ActResult:  # fmt: skip
        """A chunk for one observation ([S]) or a batch ([B, S]). A policy with named cameras (pi0,
        pi0.5: `policy()["cameras"]`) takes `images` by camera and a `prompt`; the small policy takes
        `rgb` and `instruction` as before."""
        body = self._codec.act_body(state, rgb, explore=explore, seed=seed, instruction=instruction,
                                    images=images, prompt=prompt)  # fmt: skip
        return ActResult.from_payload(self._request("POST", "/act", body))

    def send_transitions(self, batch: dict) -> dict:
        """Columnar chunk transitions (leading axis N); returns accepted / duplicate counts.

        Without `transition_id` each row gets a random id, which makes this call's own retries
        idempotent; a caller that may send the same rows again itself must give stable ids.
        """
        return self._request("POST", "/transitions", self._codec.transitions_body(batch))

    def policy(self) -> dict:
        return self._request("GET", "/v1/policy")

    def ready(self) -> dict:
        return self._request("GET", "/readyz")

    def wait_ready(self, timeout: float = 60.0) -> dict:
        """Poll /readyz until the server answers (ready or degraded)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.ready()
            except (httpx.TransportError, PolicyServerError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)


class AsyncPolicyClient:
    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout: float = 10.0,
        retries: int = 3,
        backoff: float | Backoff = 0.1,
        wire: str = "msgpack",
        max_connections: int = 100,
    ) -> None:
        self._codec = _Codec(url, token=token, wire=wire)
        self.retries = retries
        self.backoff = backoff
        _retry_backoff(backoff, retries)  # a bad schedule fails here, not at the first retry
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        self._http = httpx.AsyncClient(timeout=timeout, limits=limits)

    async def __aenter__(self) -> AsyncPolicyClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _request(self, method: str, path: str, body: dict | None = None) -> dict:
        content, headers = self._codec.encode(body) if body is not None else (None, self._codec.headers)
        backoff = _retry_backoff(self.backoff, self.retries)
        for attempt in range(self.retries + 1):
            try:
                response = await self._http.request(method, self._codec.base + path, content=content, headers=headers)
                if response.status_code not in RETRY_STATUSES or attempt == self.retries:
                    return self._codec.decode(response)
            except httpx.TransportError:
                if attempt == self.retries:
                    raise
            await backoff.sleep_async()
        raise AssertionError("unreachable")

    async def act(
        self, state, rgb=None, *, explore: bool = True, seed: int | None = None, instruction=None,
        images: dict[str, np.ndarray] | None = None, prompt: str | list[str] | None = None,
    ) -> ActResult:  # fmt: skip
        body = self._codec.act_body(state, rgb, explore=explore, seed=seed, instruction=instruction,
                                    images=images, prompt=prompt)  # fmt: skip
        return ActResult.from_payload(await self._request("POST", "/act", body))

    async def send_transitions(self, batch: dict) -> dict:
        return await self._request("POST", "/transitions", self._codec.transitions_body(batch))

    async def policy(self) -> dict:
        return await self._request("GET", "/v1/policy")

    async def ready(self) -> dict:
        return await self._request("GET", "/readyz")
