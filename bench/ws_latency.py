"""openpi websocket against HTTP msgpack on the same server, over loopback.

Starts `structrl serve` in its own process (and a private redis-server), as serve_latency.py does,
and measures from a client process:
  batch-1    serial requests from one client with the clients users run: structrl's PolicyClient
             (HTTP msgpack, httpx) and openpi-client's WebsocketClientPolicy, in alternating blocks so
             that both see the same machine: round trip p50/p99, and the server's own time p50
  raw        the same serial loop with minimal asyncio clients (a prebuilt request, raw HTTP/1.1 or
             a `websockets` connection), so the comparison is of the transports, not of the clients
  32 clients 32 concurrent websocket connections, each sending its next frame when the last reply
             arrives, against the same generator with 1 connection: requests/s, p99, mean model
             batch, server CPU per request

Usage: python bench/ws_latency.py [--checkpoint DIR] [--requests 400] [--clients 32]
Without --checkpoint a random policy of the default SFT size (width 128, depth 3) with
PushCube-v1's shapes is used.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from pathlib import Path

import numpy as np
from serve_latency import _cpu_s, _pct, load, served, server_args


def serial_pair(url: str, obs_dim: int, n: int, blocks: int = 8) -> dict:
    """PolicyClient (HTTP msgpack) and WebsocketClientPolicy, `n` requests each, in alternating blocks."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from structrl.client import PolicyClient

    host, port = url.removeprefix("http://").split(":")
    http, ws = PolicyClient(url), WebsocketClientPolicy(host, int(port))
    state = np.zeros(obs_dim, np.float32)
    calls = {"http": lambda: http.act(state).server_timing,
             "websocket": lambda: ws.infer({"observation/state": state})["server_timing"]}  # fmt: skip
    times: dict[str, list[float]] = {k: [] for k in calls}
    server: dict[str, list[float]] = {k: [] for k in calls}
    for call in calls.values():
        for _ in range(30):
            call()
    for _ in range(blocks):
        for name, call in calls.items():
            for _ in range(n // blocks):
                t0 = time.perf_counter()
                timing = call()
                times[name].append(time.perf_counter() - t0)
                server[name].append(timing["total_ms"] / 1e3)
    http.close()
    return {name: {"p50_ms": _pct(times[name], 50), "p99_ms": _pct(times[name], 99),
                   "server_p50_ms": _pct(server[name], 50)} for name in calls}  # fmt: skip


async def _ws_connection(uri: str, frame: bytes, n: int, lat: list, rows: list) -> None:
    """One websocket connection sending `frame` n times, each when the last reply has arrived."""
    import msgpack
    from websockets.asyncio.client import connect

    async with connect(uri, compression=None, max_size=None) as conn:
        await conn.recv()  # the metadata frame
        for _ in range(n):
            t0 = time.perf_counter()
            await conn.send(frame)
            reply = await conn.recv()
            lat.append(time.perf_counter() - t0)
            if isinstance(reply, str):
                raise RuntimeError(reply)
            rows.append(msgpack.unpackb(reply)["server_timing"]["batch_rows"])


def ws_load(url: str, obs_dim: int, connections: int, per_connection: int) -> dict:
    """`connections` concurrent websocket robots with a prebuilt openpi frame (a light load generator)."""
    from openpi_client import msgpack_numpy

    uri = "ws" + url.removeprefix("http") + "/"
    frame = msgpack_numpy.packb({"observation/state": np.zeros(obs_dim, np.float32), "explore": True})
    lat: list[float] = []
    rows: list[int] = []

    async def run() -> float:
        await asyncio.gather(*(_ws_connection(uri, frame, 5, [], []) for _ in range(connections)))
        t0 = time.perf_counter()
        await asyncio.gather(*(_ws_connection(uri, frame, per_connection, lat, rows) for _ in range(connections)))
        return time.perf_counter() - t0

    wall = asyncio.run(run())
    return {"connections": connections, "requests_per_s": len(lat) / wall, "p50_ms": _pct(lat, 50),
            "p99_ms": _pct(lat, 99), "mean_batch_rows": float(np.mean(rows))}  # fmt: skip


def main() -> None:
    ap = server_args(argparse.ArgumentParser())
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    from structrl.client import PolicyClient

    with served(args) as (url, ckpt, server, server_cpus, client_cpus):
        obs_dim = PolicyClient(url).policy()["obs_dim"]
        result: dict = {"checkpoint": ckpt, "max_wait_ms": args.max_wait_ms, "server_threads": args.threads,
                        "device": args.device, "server_cpus": sorted(server_cpus),
                        "client_cpus": sorted(client_cpus)}  # fmt: skip
        result["batch1"] = serial_pair(url, obs_dim, args.requests)
        result["raw_http_1"] = load(url, obs_dim, 1, args.requests)
        per = max(8, 4 * args.requests // args.clients)
        for name, conns, n in (("raw_ws_1", 1, args.requests), ("raw_ws_concurrent", args.clients, per)):
            cpu0 = _cpu_s(server.pid)
            result[name] = ws_load(url, obs_dim, conns, n)
            result[name]["server_cpu_ms_per_request"] = 1e3 * (_cpu_s(server.pid) - cpu0) / (conns * n)
    b1, one, many = result["batch1"], result["raw_ws_1"], result["raw_ws_concurrent"]
    result["ws_minus_http_p50_ms"] = b1["websocket"]["p50_ms"] - b1["http"]["p50_ms"]
    result["raw_ws_minus_http_p50_ms"] = one["p50_ms"] - result["raw_http_1"]["p50_ms"]
    result["ws_concurrency_speedup"] = many["requests_per_s"] / one["requests_per_s"]
    print(json.dumps(result, indent=2))
    print(
        f"batch-1 round trip p50 / p99: WebsocketClientPolicy {b1['websocket']['p50_ms']:.2f} / "
        f"{b1['websocket']['p99_ms']:.2f} ms, PolicyClient (HTTP msgpack) {b1['http']['p50_ms']:.2f} / "
        f"{b1['http']['p99_ms']:.2f} ms: websocket - http = {result['ws_minus_http_p50_ms']:+.2f} ms (server p50 "
        f"{b1['websocket']['server_p50_ms']:.2f} vs {b1['http']['server_p50_ms']:.2f} ms)"
    )
    print(
        f"raw clients, 1 connection: websocket p50 {one['p50_ms']:.2f} ms, HTTP p50 "
        f"{result['raw_http_1']['p50_ms']:.2f} ms ({result['raw_ws_minus_http_p50_ms']:+.2f} ms)"
    )
    print(
        f"websocket load: 1 client {one['requests_per_s']:.0f} req/s; {args.clients} clients "
        f"{many['requests_per_s']:.0f} req/s = {result['ws_concurrency_speedup']:.1f}x, p99 {many['p99_ms']:.1f} ms, "
        f"mean batch {many['mean_batch_rows']:.1f} rows, server CPU {many['server_cpu_ms_per_request']:.2f} ms/request "
        f"(1 client: {one['server_cpu_ms_per_request']:.2f})"
    )
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
