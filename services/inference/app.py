"""The FastAPI app: POST /act, POST /transitions, GET /v1/policy, /healthz, /readyz, /metrics, and
openpi's websocket protocol at `/` (see `websocket`).

`create_app` takes its collaborators (engine, replay sink, weight follower, metrics) and owns
no globals. Bodies are JSON or msgpack (`Content-Type`); responses follow `Accept`, else the
request's format. The /act answer is `structrl.api.ActResult`, the class the client parses it
with; a websocket frame is answered through the same path (`serve_act`: one batcher, one
engine). Client mistakes become 4xx with an `ErrorBody` naming the field (see `schema`);
an unexpected server fault is a 500 that names no client field. The OpenAPI document is
`openapi.finish` over FastAPI's.
"""

from __future__ import annotations

import hmac
import json
import logging
import time
from contextlib import asynccontextmanager

import numpy as np
import redis
from fastapi import FastAPI, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.inference.batcher import DynamicBatcher
from services.inference.config import AppConfig
from services.inference.engine import BatchShare, PolicyEngine
from services.inference.follower import Health, WeightFollower
from services.inference.ingest import TransitionSink
from services.inference.openapi import DESCRIPTION, Limits, finish
from services.inference.schema import (
    JSON,
    MSGPACK,
    ActRequest,
    RequestError,
    decode_body,
    media_type,
    parse_act,
    parse_transitions,
)
from services.inference.websocket import OpenpiEndpoint
from services.metrics import InferenceMetrics
from services.store import ReplayMemoryError, WeightStore
from structrl.api import ActResult, ErrorBody
from structrl.wire import jsonable, packb

log = logging.getLogger("structrl.inference")

OPEN_PATHS = frozenset(("/healthz", "/readyz"))  # reachable without the token (probes)
ROUTES = frozenset(("/act", "/transitions", "/v1/policy", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json"))
WEBSOCKET_SCHEMES = (b"Bearer", b"Api-Key")  # openpi's client sends "Api-Key <key>"


class _Guard:
    """ASGI middleware: token auth (HTTP: `Bearer`; a websocket handshake: `Bearer` or openpi's
    `Api-Key`), and request counts / latency by endpoint and status (/act also by transport)."""

    def __init__(self, app, *, token: str | None, metrics: InferenceMetrics) -> None:
        self.app = app
        self.token = token
        self.metrics = metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
            return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope["path"]
        endpoint = path if path in ROUTES else "other"  # bounded label values
        t0 = time.perf_counter()
        status = 500

        async def send_status(message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            if self.token is not None and path not in OPEN_PATHS and not self._authorized(scope, (b"Bearer",)):
                response = JSONResponse(ErrorBody("missing or wrong bearer token", "Authorization").to_payload(),
                                        status_code=401, headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
                await response(scope, receive, send_status)
                return
            await self.app(scope, receive, send_status)
        finally:
            seconds = time.perf_counter() - t0
            self.metrics.requests.labels(endpoint, str(status)).inc()
            self.metrics.latency.labels(endpoint).observe(seconds)
            if endpoint == "/act":
                self.metrics.act_requests.labels("http", str(status)).inc()
                self.metrics.act_seconds.labels("http").observe(seconds)

    async def _websocket(self, scope, receive, send) -> None:
        """A handshake without the key is refused before any frame: 401 where the server can send
        an HTTP response to a handshake, else a close (403)."""
        if self.token is None or self._authorized(scope, WEBSOCKET_SCHEMES):
            await self.app(scope, receive, send)
            return
        self.metrics.websocket_refused.inc()
        message = await receive()  # websocket.connect
        if message["type"] != "websocket.connect":
            return
        if "websocket.http.response" in scope.get("extensions", {}):
            body = json.dumps(ErrorBody("missing or wrong key: send Authorization: Api-Key <token> or Bearer <token>",
                                        "Authorization").to_payload()).encode()  # fmt: skip
            headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                       (b"www-authenticate", b"Api-Key, Bearer")]  # fmt: skip
            await send({"type": "websocket.http.response.start", "status": 401, "headers": headers})
            await send({"type": "websocket.http.response.body", "body": body})
        else:
            await send({"type": "websocket.close", "code": 1008})

    def _authorized(self, scope, schemes: tuple[bytes, ...]) -> bool:
        got = next((v for k, v in scope["headers"] if k == b"authorization"), b"")
        scheme, _, key = got.partition(b" ")
        ok = hmac.compare_digest(key, self.token.encode())  # compared whatever the scheme, in constant time
        return ok and scheme in schemes


async def read_body(request: Request, limit: int) -> bytes:
    """The body, refusing (413) anything over `limit` bytes before reading it all."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise RequestError(413, "body", f"{declared} bytes exceed the limit of {limit}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise RequestError(413, "body", f"more than the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _respond(payload: dict, request: Request, kind: str) -> Response:
    accept = request.headers.get("accept", "")
    if "msgpack" in accept or (kind == MSGPACK and "json" not in accept):
        return Response(packb(payload), media_type=MSGPACK)
    return Response(json.dumps(jsonable(payload)), media_type=JSON)


def _act_result(share: BatchShare, req: ActRequest, *, request_id: str | None, timing: dict) -> ActResult:
    """The /act answer for one request (without its batch axis when the request had none)."""
    one = (lambda x: x) if req.batched else (lambda x: x[0])
    arrays = share.policy_arrays
    return ActResult(
        action=one(share.action), clean_action=one(share.clean_action), latent=one(arrays["latent"]),
        latent_index=one(arrays["latent_index"]), log_prob=one(arrays["log_prob"]), policy_version=share.version,
        explore=req.explore, seed=req.seed, server_timing=timing, request_id=request_id,
        # what in-chain schemes need to be scored later
        target=one(arrays["target"]) if "target" in arrays else None,
        chain=one(arrays["chain"]) if "chain" in arrays else None,
    )  # fmt: skip


def create_app(
    engine: PolicyEngine,
    *,
    config: AppConfig,
    metrics: InferenceMetrics,
    health: Health | None = None,
    sink: TransitionSink | None = None,
    weights: WeightStore | None = None,
    follower: WeightFollower | None = None,
) -> FastAPI:
    """The app for `engine`. `sink` enables /transitions; `follower` keeps the weights current."""
    health = health or Health()
    calls_seen = 0

    def on_batch(rows: int, seconds: float) -> None:
        nonlocal calls_seen
        metrics.batch_rows.observe(rows)
        metrics.model_seconds.observe(seconds)
        metrics.model_calls.inc(engine.model_calls - calls_seen)
        calls_seen = engine.model_calls

    batcher = DynamicBatcher(engine.act, max_rows=config.max_batch_rows, max_wait_s=config.max_wait_ms / 1000,
                             on_batch=on_batch, thread_init=engine.init_thread)  # fmt: skip
    metrics.policy_version.set(engine.version)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await batcher.start()
        if follower is not None:
            follower.start()
        try:
            yield
        finally:
            if follower is not None:
                follower.stop()
            await batcher.stop()

    description = DESCRIPTION.format(max_body_bytes=config.max_body_bytes)
    app = FastAPI(title="StructRL inference server", version="1", description=description, lifespan=lifespan)
    app.state.engine, app.state.batcher, app.state.health = engine, batcher, health
    limits = Limits(max_rows=config.max_batch_rows, max_transitions=config.max_transitions,
                    max_body_bytes=config.max_body_bytes)  # fmt: skip

    def openapi() -> dict:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=description, routes=app.routes)
            app.openapi_schema = finish(doc, engine.spec, limits, auth=config.api_token is not None)
        return app.openapi_schema

    app.openapi = openapi

    @app.exception_handler(RequestError)
    async def _client_error(request: Request, exc: RequestError) -> JSONResponse:
        if request.url.path == "/transitions" and exc.status != 409:  # 409s are counted as unknown_version
            metrics.transitions_rejected.labels("too_large" if exc.status == 413 else "invalid").inc()
        return JSONResponse(exc.body(), status_code=exc.status)

    @app.exception_handler(Exception)
    async def _server_error(request: Request, exc: Exception) -> JSONResponse:
        log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        return JSONResponse(ErrorBody(f"server error: {type(exc).__name__}").to_payload(), status_code=500)

    async def serve_act(req: ActRequest, *, request_id: str | None, t0: float) -> ActResult:
        """One validated chunk request through the batcher: the HTTP and the websocket path."""
        share, info = await batcher.submit(req, req.rows)
        metrics.queue_wait.observe(info.queue_s)
        timing = {
            "queue_ms": 1e3 * info.queue_s, "model_ms": 1e3 * share.model_s, "batch_rows": share.batch_rows,
            "batch_requests": info.batch_requests, "total_ms": 1e3 * (time.perf_counter() - t0),
        }  # fmt: skip
        return _act_result(share, req, request_id=request_id, timing=timing)

    @app.post("/act", summary="A (noisy) action chunk for an observation")
    async def act(request: Request) -> Response:
        t0 = time.perf_counter()
        kind = media_type(request.headers.get("content-type"))
        body = decode_body(await read_body(request, config.max_body_bytes), kind)
        req = parse_act(body, engine.spec, max_rows=config.max_batch_rows)
        result = await serve_act(req, request_id=body.get("request_id"), t0=t0)
        return _respond(result.to_payload(), request, kind)

    openpi = OpenpiEndpoint(act=serve_act, describe=engine.describe, spec=engine.spec, metrics=metrics,
                            max_rows=config.max_batch_rows, max_frame_bytes=config.max_body_bytes)  # fmt: skip

    @app.websocket("/")
    async def openpi_websocket(websocket: WebSocket) -> None:
        await openpi(websocket)

    @app.post("/transitions", summary="Ingest chunk transitions")
    async def transitions(request: Request) -> Response:
        if sink is None:
            raise RequestError(404, "", "this server has no replay store (start it with a Redis)")
        kind = media_type(request.headers.get("content-type"))
        raw = await read_body(request, config.max_body_bytes)
        body = await run_in_threadpool(decode_body, raw, kind)
        fields, ids, demo = await run_in_threadpool(parse_transitions, body, engine.spec,
                                                    max_rows=config.max_transitions)  # fmt: skip
        try:
            await run_in_threadpool(_check_versions, fields["policy_version"])
            result = await run_in_threadpool(sink.write, fields, ids, demo)
        except ReplayMemoryError as e:  # Redis answered: full, not unreachable; a retry waits for room
            metrics.transitions_rejected.labels("memory_budget").inc(len(fields["action"]))
            return JSONResponse(ErrorBody(f"replay store full: {e}").to_payload(), status_code=507)
        except (redis.RedisError, OSError) as e:
            health.redis_failed(e)
            metrics.redis_up.set(0)
            metrics.transitions_rejected.labels("store_unavailable").inc(len(fields["action"]))
            return JSONResponse(ErrorBody(f"replay store unavailable, retry: {e}").to_payload(), status_code=503)
        health.redis_succeeded()
        metrics.redis_up.set(1)
        metrics.transitions_accepted.labels("online").inc(result.accepted)
        metrics.transitions_accepted.labels("demo").inc(result.demo_accepted)
        metrics.transitions_duplicate.inc(result.duplicates)
        return _respond(result.to_dict(), request, kind)

    def _check_versions(versions: np.ndarray) -> None:
        known = None
        for v in sorted(set(versions.tolist()) - {-1}):
            if engine.served(v):
                continue
            if known is None:  # a Redis error here is a 503: the version cannot be checked now
                known = set(weights.versions()) if weights is not None else set()
            if v not in known:
                metrics.transitions_rejected.labels("unknown_version").inc(len(versions))
                raise RequestError(
                    409, "policy_version", f"version {v} was never served and is not in the weight store"
                )

    @app.get("/v1/policy", summary="The served policy: shapes, action groups, exploration, version")
    async def policy() -> dict:
        return engine.describe()

    @app.get("/healthz", summary="Liveness: the process answers")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: weights loaded; 'degraded' while Redis is unreachable")
    async def readyz() -> dict:
        reasons = []
        if not health.redis_ok:
            reasons.append(f"redis unreachable, serving version {engine.version}: {health.redis_error}")
        if health.weights_error:
            reasons.append(f"newest weights rejected: {health.weights_error}")
        return {"status": "degraded" if reasons else "ready", "version": engine.version, "reasons": reasons}

    @app.get("/metrics", summary="Prometheus metrics")
    async def prometheus() -> Response:
        metrics.redis_up.set(1 if health.redis_ok else 0)
        metrics.policy_version.set(engine.version)
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    app.add_middleware(_Guard, token=config.api_token, metrics=metrics)
    return app
