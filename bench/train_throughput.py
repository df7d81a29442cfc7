"""Whole-system rollout throughput against the bare ManiSkill loop with the same policy.

bare:    one process: reset, then agent.act + env.step_chunk in a loop (the same exploration
         scheme and weights the workers use), env steps/s; measured first and again last
         ("bare_after"), so drift of the host's speed during the run shows
bare x2: two such processes at once, their env steps/s summed: what this machine's cores give
         two independent loops (a VM whose vCPUs lose time to the host when both are busy gives
         less than 2x), the ceiling for the system's 2-worker figure
system:  `structrl train` machinery (Ray actors, Redis queue, learner updates, weight
         publishing) with 1 and then 2 rollout workers; env steps/s = env steps consumed by
         the learner / wall time after the first update
Wall-clock figures on a VM depend on its host: when both vCPUs are busy the host may take a
share of their time ("steal", from /proc/stat, reported for every window). So every figure also
comes as CPU time per env step (user + system of every process of the measurement: the bare
process, or the driver with Ray's processes, the actors and redis-server), which steal does not
inflate: the system's own cost against the bare loop's. The system's CPU time is also split by
role (rollout workers, learner, evaluator, redis, driver, Ray's own processes).
Also reports learner updates/s and publish-to-rollout latency (p50/p95: time from a version's
publication until a worker acts with it, from the Redis weight-store timestamps).

The system runs as `structrl train` does (segments of the task preset's 32 chunks, 24 segments
per PPO update); `--segment-chunks 16 --segments-per-update 0` (2 segments per worker per update)
makes the learner update ~10x as often (the learner-heavy setting; docs/RESULTS.md has both).

Usage: python bench/train_throughput.py --checkpoint runs/sft10/PushCube-v1/checkpoints/latest
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time

import numpy as np


class Window:
    """CPU seconds of a process tree and the machine's steal share between start() and stop()."""

    def __init__(self, tree: bool) -> None:
        import psutil

        self.root, self.tree = psutil.Process(), tree

    def _cpu(self) -> dict[int, tuple[str, float]]:
        """pid -> (role, CPU seconds so far, user + system); roles as in `_role`."""
        import psutil

        out = {}
        for p in [self.root, *(self.root.children(recursive=True) if self.tree else [])]:
            try:
                t = p.cpu_times()  # the process's own times, not the reaped-children fields
                role = "driver" if p.pid == self.root.pid else _role(" ".join(p.cmdline()))
            except psutil.NoSuchProcess:
                continue
            out[p.pid] = (role, t.user + t.system)
        return out

    @staticmethod
    def _stat() -> tuple[int, int]:
        with open("/proc/stat") as f:
            ticks = [int(x) for x in f.readline().split()[1:]]
        return ticks[7], sum(ticks[:8])  # steal, total (user .. steal)

    def start(self) -> Window:
        self.t0, self.cpu0, self.stat0 = time.perf_counter(), self._cpu(), self._stat()
        return self

    def stop(self, env_steps: int) -> dict:
        wall, by_role = time.perf_counter() - self.t0, {}
        for pid, (role, cpu) in self._cpu().items():  # per process: one that exited meanwhile is left out
            by_role[role] = by_role.get(role, 0.0) + cpu - self.cpu0.get(pid, (role, 0.0))[1]
        steal, total = (b - a for a, b in zip(self.stat0, self._stat(), strict=True))
        out = {"env_steps": env_steps, "seconds": round(wall, 2), "env_steps_per_s": round(env_steps / wall, 1),
               "cpu_ms_per_env_step": round(1000 * sum(by_role.values()) / env_steps, 3),
               "steal_share": round(steal / max(total, 1), 3)}  # fmt: skip
        if self.tree:  # where the CPU went, ms per env step
            out["cpu_ms_per_env_step_by_role"] = {r: round(1000 * c / env_steps, 3) for r, c in sorted(by_role.items())}
        return out


def _role(cmdline: str) -> str:
    """A process's part in a system measurement, from its command line (Ray names its actor
    processes ray::<Class>)."""
    for role, mark in (("workers", "ray::RolloutWorker"), ("learner", "ray::PPOLearnerService"),
                       ("evaluator", "ray::Evaluator"), ("redis", "redis-server")):  # fmt: skip
        if mark in cmdline:
            return role
    return "ray_other"  # gcs_server, raylet, Ray's agents and idle workers


def bare_loop(checkpoint: str, env_steps: int, segment_chunks: int) -> dict:
    from services.process import init_process
    from services.train import TrainConfig, Trainer
    from structrl.agent import Agent
    from structrl.envs import ChunkedEnv
    from structrl.rollout import SegmentCollector

    init_process(torch_threads=1)  # as a rollout worker
    tr = Trainer(TrainConfig(checkpoint=checkpoint))
    agent = Agent.from_checkpoint(checkpoint, tr.exploration).eval()
    col = SegmentCollector(agent, ChunkedEnv(tr.train_env), worker_seed=0)
    col.collect(segment_chunks)  # warm-up
    done, window = 0, Window(tree=False).start()
    while done < env_steps:
        done += col.collect(segment_chunks).env_steps
    return window.stop(done)


def _bare_worker(checkpoint: str, env_steps: int, segment_chunks: int, start, results) -> None:
    start.wait()
    results.put(bare_loop(checkpoint, env_steps, segment_chunks))


def bare_parallel(checkpoint: str, env_steps: int, segment_chunks: int, n: int = 2) -> dict:
    """n bare loops in n processes started together: summed env steps/s, mean CPU per step."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    start, results = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_bare_worker, args=(checkpoint, env_steps, segment_chunks, start, results))
             for _ in range(n)]  # fmt: skip
    for p in procs:
        p.start()
    rates = [results.get() for _ in procs]
    for p in procs:
        p.join()
    steps = sum(r["env_steps"] for r in rates)
    return {"env_steps_per_s": round(sum(r["env_steps_per_s"] for r in rates), 1),
            "cpu_ms_per_env_step": round(sum(r["cpu_ms_per_env_step"] * r["env_steps"] for r in rates) / steps, 3),
            "steal_share": max(r["steal_share"] for r in rates)}  # fmt: skip


def system(checkpoint: str, workers: int, iterations: int, segment_chunks: int, per_update: int | None) -> dict:
    from services.train import TrainConfig, Trainer

    out_dir = tempfile.mkdtemp(prefix="structrl-bench-")  # a fresh run: no queue or versions of an earlier one
    cfg = TrainConfig(checkpoint=checkpoint, workers=workers, segment_chunks=segment_chunks,
                      segments_per_update=per_update or 2 * workers, max_iterations=iterations + 1, eval_every=10**6,
                      checkpoint_every=10**6, out_dir=out_dir, run_id=f"bench-w{workers}",
                      tensorboard=False)  # fmt: skip
    trainer = Trainer(cfg, log=lambda *_: None)
    try:
        trainer.start()
        first = trainer.iterate()  # excludes actor start-up
        window = Window(tree=True).start()
        stats = [trainer.iterate() for _ in range(iterations)]
        steps = stats[-1]["env_steps"] - first["env_steps"]
        measured = window.stop(steps)
        wall = measured["seconds"]
        import ray

        state = ray.get(trainer.run.learner.state.remote())
        return {"workers": workers, **measured, "updates_per_s": round(iterations / wall, 3),
                "update_seconds_mean": round(float(np.mean([s["update_seconds"] for s in stats])), 3),
                "staleness_mean": round(float(np.mean([s["staleness"] for s in stats])), 3),
                "stale_dropped_segments": stats[-1]["stale_dropped"] - first["stale_dropped"],
                "publish_to_rollout_p50_s": state["weight_latency_p50"],
                "publish_to_rollout_p95_s": state["weight_latency_p95"],
                "latency_samples": state["weight_latency_count"]}  # fmt: skip
    finally:
        trainer.close()
        shutil.rmtree(out_dir, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--iterations", type=int, default=8)
    # defaults: what `structrl train` runs (the task preset's 32-chunk segments, 24 per update);
    # --segment-chunks 16 --segments-per-update 0: the learner-heavy setting (learner updates ~10x as often)
    ap.add_argument("--segment-chunks", type=int, default=32)
    ap.add_argument("--segments-per-update", type=int, default=24, help="0: 2 per worker")
    args = ap.parse_args()
    bare = bare_loop(args.checkpoint, 3000, args.segment_chunks)
    bare2 = bare_parallel(args.checkpoint, 3000, args.segment_chunks)
    out = {"bare": bare, "bare_x2": bare2,
           "machine_scaling_2_over_1": round(bare2["env_steps_per_s"] / bare["env_steps_per_s"], 3)}  # fmt: skip
    for w in (1, 2):
        out[f"system_{w}"] = system(args.checkpoint, w, args.iterations, args.segment_chunks, args.segments_per_update)
    # the bare loop again: a host whose speed drifts during the run shows as a gap between the two
    out["bare_after"] = bare_loop(args.checkpoint, 3000, args.segment_chunks)
    rate = lambda k: out[k]["env_steps_per_s"]  # noqa: E731
    cpu = lambda k: out[k]["cpu_ms_per_env_step"]  # noqa: E731
    out["overhead_1_worker"] = round(1 - rate("system_1") / rate("bare"), 3)
    out["overhead_1_worker_vs_bare_after"] = round(1 - rate("system_1") / rate("bare_after"), 3)
    out["scaling_2_over_1"] = round(rate("system_2") / rate("system_1"), 3)
    out["system_2_over_bare_x2"] = round(rate("system_2") / rate("bare_x2"), 3)
    # CPU per env step: what the system costs beyond the bare loop, whatever the host took
    out["cpu_overhead_1_worker"] = round(cpu("system_1") / cpu("bare") - 1, 3)
    out["cpu_overhead_2_workers"] = round(cpu("system_2") / cpu("bare_x2") - 1, 3)
    # the rollout workers' own CPU per env step against the bare loop's (the same collector)
    for w in (1, 2):
        own = out[f"system_{w}"]["cpu_ms_per_env_step_by_role"].get("workers", float("nan"))
        out[f"worker_cpu_overhead_{w}"] = round(own / cpu("bare") - 1, 3)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
