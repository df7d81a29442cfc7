"""Inference-server latency, batching throughput and transition ingest, over loopback.

Starts `structrl serve` in its own process (and a private redis-server), then measures from a
client process:
  model      the engine's batch-1 forward in-process (the same code the server runs), p50
  batch-1    serial requests from one client, JSON and msgpack: client round trip p50/p99 and
             the server's own time (server_timing.total_ms) p50; overhead = server p50 - model
  32 clients 32 concurrent keep-alive connections, each sending its next msgpack /act when the
             last returns (a minimal asyncio client, so the load generator stays light), against
             the same generator with 1 connection: requests/s, p99, rows per model call, server
             CPU per request
  ingest     one client posting batches of state transitions (msgpack): transitions/s

Usage: python bench/serve_latency.py [--policy transformer_flow|pi0-tiny|pi05-tiny] [--checkpoint DIR]
       [--requests 400] [--max-wait-ms 0]
Without --checkpoint a random policy with PushCube-v1's shapes is used (latency depends on the
architecture, not on the weights): --policy transformer_flow (the default) is the small decoder of
the default SFT size (width 128, depth 3); pi0-tiny / pi05-tiny the tiny VLA preset over the base
and hand cameras at 64 px. A policy that reads a prompt (pi0, pi0.5, also from --checkpoint) gets
a random uint8 frame per camera and its task's instruction with every request (msgpack only: no
JSON batch-1 run), and no ingest run: its transitions carry frames, and the serving target is /act.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

POLICIES = ("transformer_flow", "pi0-tiny", "pi05-tiny")  # the random policies without --checkpoint
TASK, CONTROL_MODE = "PushCube-v1", "pd_ee_delta_pose"
STATE_DIM, ACTION_DIM = 25, 7  # PushCube-v1's state (in rgb mode too) and pd_ee_delta_pose's action
CAMERAS = ("base", "hand")  # the cameras a VLA's demos, evaluations and rollouts render


def _random_checkpoint(out: Path, policy: str = "transformer_flow") -> str:
    """A random `policy` (one of POLICIES) for PushCube-v1's shapes, saved under `out`."""
    if policy != "transformer_flow":
        return _random_vla_checkpoint(out, policy)
    import torch

    from structrl.checkpoint import PolicyConfig, save_checkpoint
    from structrl.data.normalize import NormStats
    from structrl.envs.groups import CONTROL_MODE_GROUPS
    from structrl.models.state_flow import FlowModelConfig, TransformerFlow

    torch.manual_seed(0)
    cfg = FlowModelConfig(state_dim=STATE_DIM, action_dim=ACTION_DIM, chunk_size=5,
                          groups=CONTROL_MODE_GROUPS[CONTROL_MODE].to_dict())  # fmt: skip
    stats = NormStats(np.zeros(STATE_DIM), np.ones(STATE_DIM), np.zeros(ACTION_DIM), np.ones(ACTION_DIM))
    path = save_checkpoint(out / "policy", model=TransformerFlow(cfg), stats=stats, step=0,
                           policy=PolicyConfig(TASK, CONTROL_MODE))  # fmt: skip
    return str(path)


def _random_vla_checkpoint(out: Path, preset: str) -> str:
    """A `pi0-tiny` / `pi05-tiny` checkpoint with random weights over CAMERAS, the task
    instructions' word vocabulary and the policy's default Euler steps, its weights perturbed so
    that no zero-initialised piece (pi0.5's adaRMS maps) stays zero, as none does once trained."""
    import torch

    from structrl.checkpoint import PolicyConfig, save_checkpoint
    from structrl.data.normalize import NormStats
    from structrl.envs.groups import action_groups
    from structrl.envs.instructions import TASK_INSTRUCTIONS
    from structrl.models import build_model
    from structrl.models.vla import WordTokenizer, preset_family, vla_preset, word_vocabulary

    family = preset_family(preset)
    words = word_vocabulary(TASK_INSTRUCTIONS.values(), pi05=family == "pi05")
    config = vla_preset(preset, action_dim=ACTION_DIM, state_dim=STATE_DIM, cameras=CAMERAS,
                        groups=action_groups(CONTROL_MODE).to_dict(),
                        tokenizer=WordTokenizer(words).spec())  # fmt: skip
    torch.manual_seed(0)
    model = build_model(family, config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    stats = NormStats(np.zeros(STATE_DIM), np.ones(STATE_DIM), np.zeros(ACTION_DIM), np.ones(ACTION_DIM))
    path = save_checkpoint(out / "policy", model=model, stats=stats, step=0,
                           policy=PolicyConfig(TASK, CONTROL_MODE, obs_mode="rgb"))  # fmt: skip
    return str(path)


def observation(info: dict, seed: int = 0) -> dict:
    """What every request sends to the served policy (its /v1/policy `info`): a zero state, and for
    a policy that reads a prompt (pi0, pi0.5) one random uint8 [H, W, 3] frame per named camera at
    the policy's image size and its task's instruction, as `PolicyClient.act` takes them."""
    obs: dict = {"state": np.zeros(info["obs_dim"], np.float32)}
    if info["prompt_required"]:
        from structrl.envs.instructions import TASK_INSTRUCTIONS

        rng = np.random.default_rng(seed)
        side = info["image_size"]
        obs["images"] = {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in info["cameras"]}
        obs["prompt"] = TASK_INSTRUCTIONS[info["task"]]
    return obs


def _pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def model_forward_ms(
    checkpoint: str, n: int, threads: int, requests: int = 1, device: str = "cpu", obs: dict | None = None
) -> float:
    """p50 of the engine's forward for `requests` one-row requests of `obs` (`observation`'s; None:
    a zero state) batched together, in-process."""
    import torch

    from services.inference.engine import PolicyEngine
    from services.inference.schema import ActRequest
    from structrl.agent import Agent

    torch.set_num_threads(threads)
    engine = PolicyEngine(Agent.from_checkpoint(checkpoint), version=0, device=device)
    obs = obs or {"state": np.zeros(engine.spec.obs_dim, np.float32)}
    # the request as the server's parser leaves it: a leading batch axis, one prompt per row
    images = {c: x[None] for c, x in obs["images"].items()} if "images" in obs else None
    req = ActRequest(state=obs["state"][None], rgb=None, explore=True, seed=None, batched=False, images=images,
                     prompt=[obs["prompt"]] if "prompt" in obs else None)  # fmt: skip
    batch = [req] * requests
    for _ in range(20):
        engine.act(batch)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        engine.act(batch)
        ts.append(time.perf_counter() - t0)
    return _pct(ts, 50)


def serial(url: str, obs: dict, n: int, wire: str) -> dict:
    """`n` requests of `obs` (`observation`'s) one after another from one PolicyClient."""
    from structrl.client import PolicyClient

    c = PolicyClient(url, wire=wire)
    kw = {"images": obs.get("images"), "prompt": obs.get("prompt")}
    for _ in range(30):
        c.act(obs["state"], **kw)
    ts, server = [], []
    t_all = time.perf_counter()
    for _ in range(n):
        t0 = time.perf_counter()
        r = c.act(obs["state"], **kw)
        ts.append(time.perf_counter() - t0)
        server.append(r.server_timing["total_ms"] / 1e3)
    wall = time.perf_counter() - t_all
    c.close()
    return {"p50_ms": _pct(ts, 50), "p99_ms": _pct(ts, 99), "server_p50_ms": _pct(server, 50),
            "server_p99_ms": _pct(server, 99), "requests_per_s": n / wall}  # fmt: skip


async def _connection(
    host: str, port: int, request: bytes, n: int, lat: list, rows: list, server: list | None = None
) -> None:
    """One keep-alive HTTP/1.1 connection sending `request` n times, one after another (its round
    trips in `lat`, server_timing's batch_rows in `rows` and total_ms in `server`)."""
    from structrl.wire import unpackb

    reader, writer = await asyncio.open_connection(host, port)
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = int(next(h for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")).split(b":")[1])
            body = await reader.readexactly(length)
            lat.append(time.perf_counter() - t0)
            if not head.startswith(b"HTTP/1.1 200"):
                raise RuntimeError(f"{head.splitlines()[0]!r}: {body[:200]!r}")
            timing = unpackb(body)["server_timing"]
            rows.append(timing["batch_rows"])
            if server is not None:
                server.append(timing["total_ms"] / 1e3)
    finally:
        writer.close()


def load(url: str, obs_dim: int, connections: int, per_connection: int, obs: dict | None = None) -> dict:
    """`connections` concurrent clients, each sending the next /act of `obs` (`observation`'s;
    None: a zero state of `obs_dim`) as soon as its last one returns.

    A minimal asyncio HTTP client (prebuilt msgpack request, raw sockets) so that on a machine
    this small the load generator does not take the CPU the server is being measured with. The
    body and its headers are PolicyClient's own (its codec), so both clients send the same bytes.
    Rows per model call: each call of k rows answers k one-row requests, each reporting k
    (server_timing.batch_rows), so the calls number sum(1 / k) and the mean per call is the
    harmonic mean of what the requests report (`mean_batch_rows`, their plain mean, weights a
    call by its rows).
    """
    from urllib.parse import urlparse

    from structrl.client import _Codec

    u = urlparse(url)
    obs = obs or {"state": np.zeros(obs_dim, np.float32)}
    codec = _Codec(url, token=None, wire="msgpack")
    body, headers = codec.encode(codec.act_body(obs["state"], None, explore=True, seed=None, instruction=None,
                                                images=obs.get("images"), prompt=obs.get("prompt")))  # fmt: skip
    head = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    request = f"POST /act HTTP/1.1\r\nHost: {u.hostname}\r\n{head}Content-Length: {len(body)}\r\n\r\n".encode() + body
    lat: list[float] = []
    rows: list[int] = []
    server: list[float] = []

    async def run() -> float:
        await asyncio.gather(*(_connection(u.hostname, u.port, request, 5, [], []) for _ in range(connections)))
        t0 = time.perf_counter()
        await asyncio.gather(*(_connection(u.hostname, u.port, request, per_connection, lat, rows, server)
                               for _ in range(connections)))  # fmt: skip
        return time.perf_counter() - t0

    wall = asyncio.run(run())
    return {"connections": connections, "requests_per_s": len(lat) / wall, "p50_ms": _pct(lat, 50),
            "p99_ms": _pct(lat, 99), "server_p50_ms": _pct(server, 50), "mean_batch_rows": float(np.mean(rows)),
            "rows_per_model_call": len(rows) / float(np.sum(1 / np.asarray(rows)))}  # fmt: skip


def ingest(url: str, info: dict, batches: int, batch: int) -> dict:
    from structrl.client import PolicyClient

    c = PolicyClient(url)
    s, ch, d = info["obs_dim"], info["chunk_size"], info["action_dim"]
    rng = np.random.default_rng(0)

    def make(k):
        return {
            "observation": {"state": rng.normal(size=(batch, s)).astype(np.float32)},
            "next_observation": {"state": rng.normal(size=(batch, s)).astype(np.float32)},
            "action": rng.normal(size=(batch, ch, d)).astype(np.float32),
            "rewards": np.zeros((batch, ch), np.float32), "done": np.zeros(batch, bool),
            "latent": rng.normal(size=(batch, ch, d)).astype(np.float32), "latent_index": np.full(batch, 3),
            "policy_version": np.zeros(batch, np.int64),
            "transition_id": [f"bench/{k}/{i}" for i in range(batch)],
        }  # fmt: skip

    payloads = [make(k) for k in range(batches)]
    c.send_transitions(make(-1))  # warm-up
    t0 = time.perf_counter()
    accepted = sum(c.send_transitions(p)["accepted"] for p in payloads)
    wall = time.perf_counter() - t0
    c.close()
    return {"transitions_per_s": accepted / wall, "accepted": accepted, "batch": batch}


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def served(args, *extra_flags: str, policy: str = "transformer_flow"):
    """`structrl serve` in its own process on a free loopback port (a private redis-server beside
    it), pinned to core 0 with this client process on the others unless --no-pin: clients stand
    in for robots on other machines and never take the server's CPU. Serves --checkpoint, or a
    random `policy` (one of POLICIES). Yields (url, checkpoint, the server process, server cores,
    client cores)."""
    from services.store import local_redis_server
    from services.store.local_redis import free_port
    from structrl.client import PolicyClient

    cores = sorted(os.sched_getaffinity(0))
    pin = not args.no_pin and len(cores) >= 2
    server_cpus, client_cpus = ({cores[0]}, set(cores[1:])) if pin else (set(cores), set(cores))
    with tempfile.TemporaryDirectory() as tmp, local_redis_server() as redis_url:
        ckpt = args.checkpoint or _random_checkpoint(Path(tmp), policy)
        port = free_port()
        server = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "serve", "--checkpoint", ckpt, "--port", str(port),
             "--redis-url", redis_url, "--replay", "bench", "--max-wait-ms", str(args.max_wait_ms),
             "--torch-threads", str(args.threads), "--device", args.device, "--log-level", "warning", *extra_flags],
            env={k: v for k, v in os.environ.items() if k != "STRUCTRL_API_TOKEN"},
            preexec_fn=lambda: os.sched_setaffinity(0, server_cpus),
        )  # fmt: skip
        os.sched_setaffinity(0, client_cpus)
        try:
            url = f"http://127.0.0.1:{port}"
            PolicyClient(url).wait_ready(120)
            yield url, ckpt, server, server_cpus, client_cpus
        finally:
            server.terminate()
            server.wait(20)


def server_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags `served` reads, shared by the serving benches (--device is each bench's own)."""
    ap.add_argument("--checkpoint")
    ap.add_argument("--requests", type=int, default=400)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--max-wait-ms", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=1, help="the server's torch threads")
    ap.add_argument("--no-pin", action="store_true", help="let server and clients share every core")
    ap.add_argument("--out")
    return ap


def main() -> None:
    ap = server_args(argparse.ArgumentParser())
    ap.add_argument("--policy", choices=POLICIES, default="transformer_flow",
                    help="the random policy served without --checkpoint")  # fmt: skip
    ap.add_argument("--gil-switch-ms", type=float, default=0.5, help="the server's GIL switch interval")
    ap.add_argument("--device", default="auto", help="server and in-process model: auto (cuda if present), cpu, cuda")
    args = ap.parse_args()
    if args.device == "auto":
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    from structrl.client import PolicyClient

    with served(args, "--gil-switch-ms", str(args.gil_switch_ms), policy=args.policy) as (
        url, ckpt, server, server_cpus, client_cpus,
    ):  # fmt: skip
        info = PolicyClient(url).policy()
        obs = observation(info)
        vla = info["prompt_required"]  # named cameras and a prompt: msgpack only, no state-transition ingest
        result: dict = {"checkpoint": ckpt, "policy": "checkpoint" if args.checkpoint else args.policy,
                        "cameras": list(obs.get("images", ())), "image_size": info["image_size"] if vla else None,
                        "max_wait_ms": args.max_wait_ms, "server_threads": args.threads,
                        "gil_switch_ms": args.gil_switch_ms, "device": args.device,
                        "server_cpus": sorted(server_cpus), "client_cpus": sorted(client_cpus)}  # fmt: skip
        result["model_forward_p50_ms"] = model_forward_ms(ckpt, args.requests, args.threads, device=args.device,
                                                          obs=obs)  # fmt: skip
        # the floor under the 32-client latency: one forward of a full batch, with no server
        result[f"model_forward_batch{args.clients}_p50_ms"] = model_forward_ms(
            ckpt, max(20, args.requests // 8), args.threads, requests=args.clients, device=args.device, obs=obs
        )
        for wire in ("msgpack",) if vla else ("json", "msgpack"):
            result[f"batch1_{wire}"] = serial(url, obs, args.requests, wire)
        per = max(8, 4 * args.requests // args.clients)
        for name, conns, n in (("serial_load", 1, args.requests), ("concurrent", args.clients, per)):
            cpu0 = _cpu_s(server.pid)
            result[name] = load(url, info["obs_dim"], conns, n, obs=obs)
            result[name]["server_cpu_ms_per_request"] = 1e3 * (_cpu_s(server.pid) - cpu0) / (conns * n)
        if not vla:
            result["ingest"] = ingest(url, info, batches=20, batch=512)
    b1, one, cc = result["batch1_msgpack"], result["serial_load"], result["concurrent"]
    result["batch1_overhead_ms"] = b1["server_p50_ms"] - result["model_forward_p50_ms"]
    result["concurrency_speedup"] = cc["requests_per_s"] / one["requests_per_s"]
    result["concurrency_p99_ratio"] = cc["p99_ms"] / one["p99_ms"]
    print(json.dumps(result, indent=2))
    js = result.get("batch1_json")
    print(
        f"{result['policy']}: model forward p50 {result['model_forward_p50_ms']:.2f} ms (batch of {args.clients}: "
        f"{result[f'model_forward_batch{args.clients}_p50_ms']:.2f} ms); PolicyClient batch-1 (msgpack): server p50 "
        f"{b1['server_p50_ms']:.2f} ms = forward + {result['batch1_overhead_ms']:.2f} ms overhead, round trip p50 "
        f"{b1['p50_ms']:.2f} / p99 {b1['p99_ms']:.2f} ms; "
        + (f"json round trip p50 {js['p50_ms']:.2f} / p99 {js['p99_ms']:.2f} ms" if js else "no json run (images)")
    )
    print(
        f"load generator: 1 client {one['requests_per_s']:.0f} req/s (p50 {one['p50_ms']:.2f} / p99 "
        f"{one['p99_ms']:.1f} ms, server p50 {one['server_p50_ms']:.2f} ms); {args.clients} "
        f"clients {cc['requests_per_s']:.0f} req/s = {result['concurrency_speedup']:.1f}x, p99 {cc['p99_ms']:.1f} ms "
        f"= {result['concurrency_p99_ratio']:.1f}x, {cc['rows_per_model_call']:.1f} rows per model call (mean batch "
        f"a request saw {cc['mean_batch_rows']:.1f}), server CPU {cc['server_cpu_ms_per_request']:.2f} ms/request "
        f"(1 client: {one['server_cpu_ms_per_request']:.2f})"
    )
    if "ingest" in result:
        ing = result["ingest"]
        print(f"ingest: {ing['transitions_per_s']:.0f} transitions/s in batches of {ing['batch']}")
    else:
        print("ingest: not run (a VLA's transitions carry frames; the serving target is /act)")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
