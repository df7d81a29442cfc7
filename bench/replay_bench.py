"""Replay throughput against a real redis-server: the records layout against the previous one-key-
per-record msgpack layout (loaded from a git commit and measured in the same run), and camera images.

  state      PickCube-v1 shapes (S = 42, C = 5, D = 7; 660-byte records): ingest transitions/s from one
             client (add_many_idempotent, batches of 512 with ids) and MixedSampler.sample(256) p50 / p99
             from `--transitions` online + 1/10 as many demo transitions, old and new layout in
             alternating rounds so that both see the same load
  http       POST /transitions through `structrl serve` from one PolicyClient (batches of 512 with ids, the
             body of bench/serve_latency.py; the server on one core and the client on the other), the
             current tree and the baseline commit's tree (`git archive`), alternating
  awac       critic updates/s of the learner loop `update(sampler.sample(256))` with the old and the
             new sampler in alternating rounds; the update alone on cached minibatches, against the
             update of --update-baseline's structrl/learners/awac.py with that commit's critic
             (structrl/algos/awac.py) in rotating order (wall-clock and CPU-time ratios), the current
             update at each of --critic-precisions (float32, bfloat16); critic + actor
  images     two cameras (obs_images/<camera> and next_obs_images/<camera>: four images per
             transition) at 64x64 and 224x224, Zstandard, PNG and JPEG quality 90 (--image-codecs):
             bytes per transition in Redis,
             encode and decode time per image, ingest/s, sample 256 p50 / p99 with 1 and 2 decode
             threads; frames rendered by ManiSkill (PickCube-v1, the base camera and the render camera)
             or, with --images synthetic, drawn; at 64x64 the learner loop draw(256) + critic update
             with serial draws and with PrefetchSampler (the next draw decoded during the update):
             how long each update waited for its rows

Usage: python bench/replay_bench.py [--baseline 6b62a7a] [--update-baseline 375a81a] [--transitions 20000]
       [--sections state,http,awac,images] [--images maniskill|synthetic] [--image-loop-updates 60] [--out FILE]
The machine's load average and CPU steal over the run are reported with the figures.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from awac_throughput import _checkpoint, _rows  # noqa: E402 - the same shapes and policy as that bench

BATCH = 512


def _cpu_times() -> tuple[float, float]:
    """(total, steal) jiffies of all CPUs since boot (/proc/stat)."""
    fields = [float(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    return sum(fields), fields[7]


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": len(a)}


def _baseline_tree(commit: str, out: Path) -> Path:
    """The baseline commit's services/ and structrl/ (git archive: the checkout is not touched)."""
    data = subprocess.run(["git", "archive", commit, "services", "structrl", "bench"], cwd=ROOT, check=True,
                          capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=io.BytesIO(data)) as archive:
        archive.extractall(out, filter="data")
    return out


def _baseline_replay(tree: Path):
    """The baseline's services/store/replay.py as a module beside the current package (it uses only
    keys, serialize and wire, which are unchanged)."""
    spec = importlib.util.spec_from_file_location("replay_baseline", tree / "services/store/replay.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _fill(impl, client, name: str, n: int, rng, *, ids: bool) -> tuple:
    online = impl.ReplayBuffer(client, f"{name}-online", capacity=n)
    demo = impl.ReplayBuffer(client, f"{name}-demo", capacity=n)
    for start in range(0, n, BATCH):
        rows = _rows(rng, min(BATCH, n - start))
        if ids:
            online.add_many_idempotent([f"{name}/{start + i}" for i in range(len(rows["done"]))], rows)
        else:
            online.add(rows)
    demo.add(_rows(rng, max(1, n // 10)))
    return online, demo, impl.MixedSampler(online, demo)


def state_section(impls: dict, client, args, rng) -> dict:
    out: dict = {}
    batches = [_rows(rng, BATCH) for _ in range(40)]
    samplers = {name: _fill(impl, client, f"s-{name}", args.transitions, rng, ids=True)[2]
                for name, impl in impls.items()}  # fmt: skip
    ingest = {name: [] for name in impls}
    lat = {name: [] for name in impls}
    for rnd in range(args.rounds):
        for name, impl in impls.items():
            buf = impl.ReplayBuffer(client, f"i-{name}-{rnd}", capacity=200_000)
            t0 = time.perf_counter()
            for k, b in enumerate(batches):
                buf.add_many_idempotent([f"{rnd}/{k}/{i}" for i in range(BATCH)], b)
            ingest[name].append(len(batches) * BATCH / (time.perf_counter() - t0))
            buf.clear()
            s = samplers[name]
            for _ in range(10):
                s.sample(256, rng)
            for _ in range(args.draws // args.rounds):
                t0 = time.perf_counter()
                s.sample(256, rng)
                lat[name].append(time.perf_counter() - t0)
    for name in impls:
        out[name] = {"ingest_per_s": float(np.median(ingest[name])), "ingest_rounds": ingest[name],
                     "sample256": _pct(lat[name])}  # fmt: skip
    return out


def _http_ingest(url: str, info: dict, *, batches: int, tag: str, rng) -> float:
    """Transitions/s of `batches` POSTs of BATCH rows from one PolicyClient (ids unique to `tag`)."""
    from structrl.client import PolicyClient

    s, c, d = info["obs_dim"], info["chunk_size"], info["action_dim"]

    def body(k: int) -> dict:
        f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
        return {"observation": {"state": f32(BATCH, s)}, "next_observation": {"state": f32(BATCH, s)},
                "action": f32(BATCH, c, d), "rewards": np.zeros((BATCH, c), np.float32),
                "done": np.zeros(BATCH, bool), "latent": f32(BATCH, c, d),
                "latent_index": np.zeros(BATCH, np.int64), "policy_version": np.zeros(BATCH, np.int64),
                "transition_id": [f"{tag}/{k}/{i}" for i in range(BATCH)]}  # fmt: skip

    client = PolicyClient(url)
    payloads = [body(k) for k in range(batches)]
    client.send_transitions(body(-1))  # warm-up
    t0 = time.perf_counter()
    accepted = sum(client.send_transitions(p)["accepted"] for p in payloads)
    wall = time.perf_counter() - t0
    client.close()
    if accepted != batches * BATCH:
        raise RuntimeError(f"{accepted} of {batches * BATCH} transitions accepted")
    return accepted / wall


def http_section(trees: dict, redis_url: str, ckpt: str, args, rng) -> dict:
    from services.store.local_redis import free_port
    from structrl.client import PolicyClient

    cores = sorted(os.sched_getaffinity(0))
    server_cpus, client_cpus = ({cores[0]}, set(cores[1:])) if len(cores) >= 2 else (set(cores), set(cores))
    servers = {}
    try:
        for name, tree in trees.items():
            port = free_port()
            env = {k: v for k, v in os.environ.items() if k != "STRUCTRL_API_TOKEN"} | {"PYTHONPATH": str(tree)}
            servers[name] = (subprocess.Popen(
                [sys.executable, "-m", "services.cli", "serve", "--checkpoint", ckpt, "--port", str(port),
                 "--redis-url", redis_url, "--replay", f"http-{name}", "--torch-threads", "1", "--log-level",
                 "warning"], cwd=tree, env=env, preexec_fn=lambda: os.sched_setaffinity(0, server_cpus),
            ), f"http://127.0.0.1:{port}")  # fmt: skip
        os.sched_setaffinity(0, client_cpus)
        for _, url in servers.values():
            PolicyClient(url).wait_ready(300)
        info = PolicyClient(next(iter(servers.values()))[1]).policy()
        rates = {name: [] for name in servers}
        for rnd in range(args.rounds):
            for name, (_, url) in servers.items():
                rates[name].append(_http_ingest(url, info, batches=args.http_batches, tag=f"{name}{rnd}", rng=rng))
    finally:
        os.sched_setaffinity(0, set(cores))
        for proc, _ in servers.values():
            proc.terminate()
            proc.wait(30)
    return {name: {"ingest_per_s": float(np.median(r)), "rounds": r} for name, r in rates.items()}


def _baseline_learner(tree: Path):
    """The baseline's structrl/learners/awac.py as a module beside the current package, importing
    the baseline's structrl/algos/awac.py (its critic and losses) in place of the current one; the
    rest (agent, checkpoint, train state) is the current package's."""
    modules = {}
    for name, path in (("awac_algos_baseline", "structrl/algos/awac.py"),
                       ("awac_learner_baseline", "structrl/learners/awac.py")):  # fmt: skip
        spec = importlib.util.spec_from_file_location(name, tree / path)
        modules[name] = importlib.util.module_from_spec(spec)
        sys.modules[name] = modules[name]  # its dataclasses look their module up
    current = sys.modules.get("structrl.algos.awac")
    sys.modules["structrl.algos.awac"] = modules["awac_algos_baseline"]
    try:
        for module in modules.values():
            module.__spec__.loader.exec_module(module)
    finally:
        if current is None:
            del sys.modules["structrl.algos.awac"]
        else:
            sys.modules["structrl.algos.awac"] = current
    return modules["awac_learner_baseline"]


def awac_section(impls: dict, client, ckpt: str, args, rng, tree: Path) -> dict:
    import torch

    from structrl.agent import ExplorationSpec
    from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent

    def make(cls, **cfg):
        torch.manual_seed(0)
        return cls(t1_agent(ckpt, ExplorationSpec("structrl", 0.1)), AWACUpdateConfig(**cfg))

    # the current update at each --critic-precisions, and the baseline commit's (float32)
    learners = {("new" if p == "float32" else f"new_{p}"): make(AWACLearner, critic_precision=p)
                for p in args.critic_precisions.split(",")}  # fmt: skip
    learner = next(iter(learners.values()))
    learners["baseline"] = make(_baseline_learner(tree).AWACLearner)
    samplers = {name: _fill(impl, client, f"a-{name}", args.transitions, rng, ids=False)[2]
                for name, impl in impls.items()}  # fmt: skip
    cached = [samplers["new"].sample(256, rng) for _ in range(8)]
    for b in cached[:3]:
        for lrn in learners.values():
            lrn.update(b, actor=False)
    loop = {name: [] for name in impls}
    alone = {name: [] for name in learners}
    cpu = {name: [] for name in learners}  # updates per second of the process's CPU time: less sensitive to load
    order = list(learners.items())
    for rnd in range(args.rounds):
        for name, s in samplers.items():
            t0 = time.perf_counter()
            for _ in range(args.updates):
                learner.update(s.sample(256, rng), actor=False)
            loop[name].append(args.updates / (time.perf_counter() - t0))
        for name, lrn in order[rnd % len(order):] + order[: rnd % len(order)]:  # each goes first in turn
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(args.updates):
                lrn.update(cached[i % len(cached)], actor=False)
            alone[name].append(args.updates / (time.perf_counter() - t0))
            cpu[name].append(args.updates / (time.process_time() - c0))
    t0 = time.perf_counter()
    n_actor = max(10, args.updates // 4)
    for _ in range(n_actor):
        learner.update(samplers["new"].sample(256, rng), actor=True)
    out = {f"loop_{name}_critic_updates_per_s": float(np.median(r)) for name, r in loop.items()}
    med_ratio = lambda r, a, b: float(np.median([x / y for x, y in zip(r[a], r[b], strict=True)]))  # noqa: E731
    for name in learners:
        if name == "baseline":
            continue
        suffix = name.removeprefix("new")
        out |= {f"update_alone{suffix}_critic_updates_per_s": float(np.median(alone[name])),
                f"update_alone{suffix}_ratio_median": med_ratio(alone, name, "baseline"),
                f"update_alone{suffix}_cpu_ratio_median": med_ratio(cpu, name, "baseline")}  # fmt: skip
    out |= {"update_alone_baseline_critic_updates_per_s": float(np.median(alone["baseline"])),
            "update_baseline": args.update_baseline, "torch_threads": torch.get_num_threads(),
            "loop_new_critic_actor_updates_per_s": n_actor / (time.perf_counter() - t0),
            "rounds": {"loop": loop, "alone": alone, "alone_cpu": cpu}}  # fmt: skip
    return out


def _frames(kind: str, size: int, n: int, rng) -> dict[str, np.ndarray]:
    """[n, size, size, 3] frames per camera: ManiSkill renders of PickCube-v1 under random actions."""
    if kind == "synthetic":
        y, x = np.mgrid[0:size, 0:size] / size
        base = np.stack([x * 180 + 40, y * 160 + 50, (x + y) * 90 + 30], -1)
        return {cam: np.clip(base[None] + rng.normal(0, 3, (n, size, size, 3)), 0, 255).astype(np.uint8)
                for cam in ("base", "hand")}  # fmt: skip
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401 - registers the tasks

    env = gym.make("PickCube-v1", obs_mode="rgb", render_mode="rgb_array", sim_backend="cpu", render_backend="cpu",
                   sensor_configs={"width": size, "height": size},
                   human_render_camera_configs={"width": size, "height": size})  # fmt: skip
    out: dict[str, list] = {"base": [], "hand": []}
    for i in range(n):
        if i % 16 == 0:
            env.reset(seed=int(rng.integers(1 << 30)))
        obs, *_ = env.step(env.action_space.sample())
        out["base"].append(np.asarray(obs["sensor_data"]["base_camera"]["rgb"][0]))
        out["hand"].append(np.asarray(env.render()[0]))
    env.close()
    return {k: np.stack(v).astype(np.uint8) for k, v in out.items()}


def _loop_waits(client, name: str, n: int, learner, update_batch: dict, args, rng) -> dict:
    """The learner loop `draw(256)` then `update` (a state minibatch, 1 critic update) on 2 decode
    threads, serial draws against PrefetchSampler in alternating rounds: how long each update
    waited for its rows, p50 / p99, and the loop's critic updates/s."""
    from services.store import MixedSampler, ReplayBuffer
    from services.store.replay import PrefetchSampler

    waits: dict[str, list] = {"serial": [], "prefetch": []}
    rates: dict[str, list] = {"serial": [], "prefetch": []}
    for rnd in range(args.rounds):
        for mode in ("serial", "prefetch") if rnd % 2 == 0 else ("prefetch", "serial"):
            sampler = MixedSampler(*(ReplayBuffer(client, f"{name}-{part}", capacity=n, decode_threads=2)
                                     for part in ("online", "demo")))  # fmt: skip
            draw_rng = np.random.default_rng(int(rng.integers(1 << 30)))
            prefetch = PrefetchSampler(sampler, 256, draw_rng) if mode == "prefetch" else None
            draw = prefetch.draw if prefetch else lambda s=sampler, r=draw_rng: s.draw(256, r)
            draw()
            learner.update(update_batch, actor=False)
            t_loop = time.perf_counter()
            for _ in range(args.image_loop_updates):
                t0 = time.perf_counter()
                draw()
                waits[mode].append(time.perf_counter() - t0)
                learner.update(update_batch, actor=False)
            rates[mode].append(args.image_loop_updates / (time.perf_counter() - t_loop))
            if prefetch:
                prefetch.close()
    return {f"loop_wait256_{m}": _pct(w) | {"critic_updates_per_s": float(np.median(rates[m]))}
            for m, w in waits.items()}  # fmt: skip


def images_section(client, args, rng, ckpt: str) -> dict:
    from services.store import ImageCodec, MixedSampler, ReplayBuffer
    from structrl.agent import ExplorationSpec
    from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent

    learner = AWACLearner(t1_agent(ckpt, ExplorationSpec("structrl", 0.1)), AWACUpdateConfig())
    update_batch = _rows(rng, 256)
    out: dict = {}
    for size in (64, 224):
        frames = _frames(args.images, size, 64, rng)
        n = args.image_transitions
        for codec_name in args.image_codecs.split(","):
            fmt, _, quality = codec_name.partition("@")
            codec = ImageCodec(fmt, int(quality)) if quality else ImageCodec(fmt)
            for fields in ("obs+next", "obs") if size == 64 else ("obs+next",):
                key = f"{size}x{size}/{codec_name}/{fields}"
                rows = _rows(rng, n)
                idx = np.arange(n) % 64
                for cam, f in frames.items():
                    rows[f"obs_images/{cam}"] = f[idx]
                    if fields == "obs+next":
                        rows[f"next_obs_images/{cam}"] = f[(idx + 1) % 64]
                codecs = {"base": codec, "hand": codec}
                name = f"img-{size}-{codec_name.replace('@', '')}-{fields.replace('+', '-')}"
                online = ReplayBuffer(client, f"{name}-online", capacity=n, image_codecs=codecs, decode_threads=2)
                demo = ReplayBuffer(client, f"{name}-demo", capacity=n, image_codecs=codecs, decode_threads=2)
                t0 = time.perf_counter()
                for start in range(0, n, 128):
                    part = {k: v[start : start + 128] for k, v in rows.items()}
                    online.add_many_idempotent([f"{start + i}" for i in range(len(part["done"]))], part)
                ingest = n / (time.perf_counter() - t0)
                demo.add({k: v[: n // 4] for k, v in rows.items()})
                enc, dec, sizes = [], [], []
                for f in frames["base"][:32]:
                    t0 = time.perf_counter()
                    data = codec.encode(f)
                    enc.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    codec.decode(data, f.shape, "bench")
                    dec.append(time.perf_counter() - t0)
                    sizes.append(len(data))
                mem = online.memory()
                res = {"bytes_per_transition": mem.bytes_per_transition, "images_per_transition": 2 * len(frames)
                       if fields == "obs+next" else len(frames), "image_bytes_mean": float(np.mean(sizes)),
                       "raw_image_bytes": size * size * 3, "encode_ms_per_image": 1e3 * float(np.median(enc)),
                       "decode_ms_per_image": 1e3 * float(np.median(dec)), "ingest_per_s": ingest,
                       "transitions_stored": n}  # fmt: skip
                for threads in (1, 2):
                    readers = [ReplayBuffer(client, f"{name}-{part}", capacity=n, decode_threads=threads)
                               for part in ("online", "demo")]  # fmt: skip
                    sampler = MixedSampler(*readers)
                    sampler.sample(256, rng)
                    lat, deadline = [], time.monotonic() + args.image_seconds
                    while len(lat) < args.image_draws and (len(lat) < 10 or time.monotonic() < deadline):
                        t0 = time.perf_counter()
                        sampler.sample(256, rng)
                        lat.append(time.perf_counter() - t0)
                    res[f"sample256_threads{threads}"] = _pct(lat)
                if size == 64 and args.image_loop_updates:
                    res |= _loop_waits(client, name, n, learner, update_batch, args, rng)
                out[key] = res
                online.clear()
                demo.clear()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", default="6b62a7a", help="the commit whose replay is the old path")
    ap.add_argument("--update-baseline", default="375a81a", help="the commit whose AWAC update is the old one")
    ap.add_argument("--transitions", type=int, default=20_000)
    ap.add_argument("--draws", type=int, default=600)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--updates", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the learner")
    ap.add_argument("--critic-precisions", default="float32,bfloat16",
                    help="awac: the current update at each of these (AWACUpdateConfig.critic_precision)")  # fmt: skip
    ap.add_argument("--http-batches", type=int, default=40)
    ap.add_argument("--images", choices=("maniskill", "synthetic"), default="maniskill")
    ap.add_argument("--image-transitions", type=int, default=1024)
    ap.add_argument("--image-codecs", default="zstd,png,jpeg@90", help="comma-separated; jpeg@Q: JPEG at quality Q")
    ap.add_argument("--image-draws", type=int, default=200)
    ap.add_argument("--image-seconds", type=float, default=15.0, help="per configuration: at least 10 draws")
    ap.add_argument(
        "--image-loop-updates",
        type=int,
        default=60,
        help="64x64: draw + update loop per round, serial and prefetched (0: skip)",
    )
    ap.add_argument("--sections", default="state,http,awac,images")
    ap.add_argument("--out")
    args = ap.parse_args()
    sections = set(args.sections.split(","))

    from services import store as new_store
    from services.process import init_process
    from services.store import connect, local_redis_server

    init_process(torch_threads=args.threads)
    rng = np.random.default_rng(0)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()  # fmt: skip
    result: dict = {"commit": commit, "baseline": args.baseline, "date": time.strftime("%Y-%m-%d"),
                    "args": vars(args), "cpus": os.cpu_count()}  # fmt: skip
    total0, steal0 = _cpu_times()
    load0 = os.getloadavg()
    t_start = time.time()
    with tempfile.TemporaryDirectory() as tmp, local_redis_server(maxmemory="8gb") as url:
        client = connect(url)
        tree = _baseline_tree(args.baseline, Path(tmp) / "baseline")
        impls = {"old": _baseline_replay(tree), "new": new_store}
        ckpt = _checkpoint(Path(tmp))
        if "state" in sections:
            result["state"] = state_section(impls, client, args, rng)
        if "http" in sections:
            result["http"] = http_section({"old": tree, "new": ROOT}, url, ckpt, args, rng)
        if "awac" in sections:
            update_tree = tree if args.update_baseline == args.baseline else _baseline_tree(
                args.update_baseline, Path(tmp) / "update-baseline")  # fmt: skip
            result["awac"] = awac_section(impls, client, ckpt, args, rng, update_tree)
        if "images" in sections:
            result["images"] = images_section(client, args, rng, ckpt)
    total1, steal1 = _cpu_times()
    result["machine"] = {"loadavg_start": load0, "loadavg_end": os.getloadavg(), "wall_s": time.time() - t_start,
                         "steal_pct": 100 * (steal1 - steal0) / max(total1 - total0, 1)}  # fmt: skip
    print(json.dumps(result, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
