"""Prometheus metrics shared by the services. Each process builds its own `CollectorRegistry`
(no module-level registry) and serves it on a port of its choosing.

The rollout actors and the PPO learner are Ray actors: their metrics are also recorded through
`ray.util.metrics`, which every Ray node's metrics agent exports on its metrics-export port,
so any Ray cluster carries them in its own pipeline (found through Ray's Prometheus
service-discovery file). Ray exports a metric `structrl_x` as `ray_structrl_x_1` (its namespace
and OpenTelemetry's unit suffix); `RAY_METRIC_RELABEL` gives them back the names and the
labels the prometheus-client endpoints use, so a dashboard reads either source.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

# Prometheus metric_relabel_configs for a scrape of Ray's metrics agents: `ray_structrl_<name>`
# (+ `_total`, `_bucket`, `_sum`, `_count`) becomes `structrl_<name>` with the same suffix. Older
# OpenTelemetry Prometheus exporters under Ray also append the dimensionless unit, `_1`, before the
# suffix (`ray_structrl_<name>_1_total`); that form is matched too.
RAY_METRIC_RELABEL = [
    {
        "source_labels": ["__name__"],
        "regex": "ray_(structrl_.+?)(?:_1)?(_total|_bucket|_sum|_count)?",
        "target_label": "__name__",
        "replacement": "${1}${2}",
    }
]


def serve(registry: CollectorRegistry, *, host: str = "127.0.0.1", port: int = 0) -> int:
    """Serve `registry` over HTTP; returns the bound port (a free one when port=0)."""
    server, _ = start_http_server(port, addr=host, registry=registry)
    return server.server_port


class _Recorded:
    """One metric recorded in the process's registry and, inside a Ray worker, through
    ray.util.metrics with the same name, description and label values."""

    __slots__ = ("_prom", "_ray", "_tags")

    def __init__(self, prom, ray_metric, tags: dict[str, str]) -> None:
        self._prom, self._ray, self._tags = prom, ray_metric, tags

    def inc(self, value: float = 1.0) -> None:
        self._prom.inc(value)
        if self._ray is not None and value > 0:  # Ray's Counter refuses 0 (a chunk that ended no episode)
            self._ray.inc(value, tags=self._tags)

    def set(self, value: float) -> None:
        self._prom.set(value)
        if self._ray is not None:
            self._ray.set(value, tags=self._tags)

    def observe(self, value: float) -> None:
        self._prom.observe(value)
        if self._ray is not None:
            self._ray.observe(value, tags=self._tags)


class _Metrics:
    """Builds `_Recorded` metrics with fixed label values (one set per process)."""

    def __init__(self, registry: CollectorRegistry, tags: dict[str, str]) -> None:
        import ray

        self.registry, self.tags = registry, tags
        self._ray = ray.is_initialized()  # in an actor or a driver; elsewhere the registry only

    def _make(self, prom_cls, ray_name: str, name: str, doc: str, **kw) -> _Recorded:
        keys = list(self.tags)
        prom = prom_cls(name, doc, keys, registry=self.registry, **kw)
        prom = prom.labels(**self.tags) if keys else prom
        ray_metric = None
        if self._ray:
            import ray.util.metrics as ray_metrics

            extra = {"boundaries": list(kw.get("buckets", Histogram.DEFAULT_BUCKETS))[:-1]} if "buckets" in kw else {}
            ray_metric = getattr(ray_metrics, ray_name)(name, description=doc, tag_keys=tuple(keys), **extra)
        return _Recorded(prom, ray_metric, self.tags)

    def counter(self, name: str, doc: str) -> _Recorded:
        return self._make(Counter, "Counter", name, doc)

    def gauge(self, name: str, doc: str) -> _Recorded:
        return self._make(Gauge, "Gauge", name, doc)

    def histogram(self, name: str, doc: str) -> _Recorded:
        return self._make(Histogram, "Histogram", name, doc, buckets=Histogram.DEFAULT_BUCKETS)


@dataclass
class RolloutMetrics:
    registry: CollectorRegistry
    env_steps: _Recorded
    episodes: _Recorded
    successes: _Recorded
    segments: _Recorded
    policy_version: _Recorded
    steps_per_second: _Recorded
    segment_seconds: _Recorded
    redis_retries: _Recorded

    @classmethod
    def create(cls, worker: str) -> RolloutMetrics:
        m = _Metrics(CollectorRegistry(), {"worker": worker})
        return cls(
            registry=m.registry,
            env_steps=m.counter("structrl_rollout_env_steps", "Env steps executed"),
            episodes=m.counter("structrl_rollout_episodes", "Episodes finished"),
            successes=m.counter("structrl_rollout_successes", "Successful episodes"),
            segments=m.counter("structrl_rollout_segments", "Segments pushed"),
            policy_version=m.gauge("structrl_rollout_policy_version", "Policy version acting"),
            steps_per_second=m.gauge("structrl_rollout_env_steps_per_second", "Env steps/s of the last segment"),
            segment_seconds=m.histogram("structrl_rollout_segment_seconds", "Time to collect a segment"),
            redis_retries=m.counter(
                "structrl_rollout_redis_retries", "Redis operations retried while Redis was unreachable"
            ),
        )


LEARNER_GAUGES = (
    "loss",
    "loss_policy",
    "loss_value",
    "approx_kl",
    "clip_fraction",
    "entropy",
    "grad_norm_actor",
    "grad_norm_value",
    "grad_norm_noise",
    "return_scale",
    "sigma_pos",
    "sigma_rot",
    "sigma_grip",
    "return_mean",
    "value_mean",
)


@dataclass
class LearnerMetrics:
    registry: CollectorRegistry
    updates: _Recorded
    policy_version: _Recorded
    queue_depth: _Recorded
    stale_dropped: _Recorded
    staleness: _Recorded
    update_seconds: _Recorded
    env_steps: _Recorded
    success_rate: _Recorded
    eval_success: _Recorded
    redis_retries: _Recorded
    stats: dict[str, _Recorded]

    @classmethod
    def create(cls) -> LearnerMetrics:
        m = _Metrics(CollectorRegistry(), {})
        return cls(
            registry=m.registry,
            updates=m.counter("structrl_learner_updates", "PPO updates"),
            policy_version=m.gauge("structrl_learner_policy_version", "Newest published policy version"),
            queue_depth=m.gauge("structrl_rollout_queue_depth", "Segments waiting in the rollout queue"),
            stale_dropped=m.gauge("structrl_rollout_stale_dropped", "Segments dropped as too stale"),
            staleness=m.gauge("structrl_learner_batch_staleness", "Mean version lag of consumed segments"),
            update_seconds=m.histogram("structrl_learner_update_seconds", "Time of one PPO update"),
            env_steps=m.counter("structrl_learner_env_steps", "Env steps consumed by the learner"),
            success_rate=m.gauge("structrl_train_success_rate", "Success rate of episodes in the last update"),
            eval_success=m.gauge("structrl_eval_success_rate", "Success at end on the fixed evaluation seeds"),
            redis_retries=m.counter(
                "structrl_learner_redis_retries", "Redis operations retried while Redis was unreachable"
            ),
            stats={k: m.gauge(f"structrl_learner_{k}", f"PPO diagnostic {k}") for k in LEARNER_GAUGES},
        )


LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


@dataclass
class InferenceMetrics:
    registry: CollectorRegistry
    requests: Counter  # labels: endpoint, status
    latency: Histogram  # labels: endpoint
    act_requests: Counter  # labels: transport (http, websocket), status
    act_seconds: Histogram  # labels: transport
    websocket_connections: Gauge
    websocket_refused: Counter
    batch_rows: Histogram
    queue_wait: Histogram
    model_seconds: Histogram
    model_calls: Counter
    policy_version: Gauge
    weight_swaps: Counter
    weight_errors: Counter
    redis_up: Gauge
    transitions_accepted: Counter  # labels: buffer
    transitions_duplicate: Counter
    transitions_rejected: Counter  # labels: reason

    @classmethod
    def create(cls) -> InferenceMetrics:
        r = CollectorRegistry()
        return cls(
            registry=r,
            requests=Counter(
                "structrl_inference_requests", "HTTP requests by endpoint, status", ["endpoint", "status"], registry=r
            ),
            latency=Histogram(
                "structrl_inference_request_seconds", "Request latency in the server", ["endpoint"],
                buckets=LATENCY_BUCKETS, registry=r,
            ),
            act_requests=Counter(
                "structrl_inference_act_requests", "Chunk requests (POST /act, websocket frames) by transport, status",
                ["transport", "status"], registry=r,
            ),
            act_seconds=Histogram(
                "structrl_inference_act_seconds", "Chunk request latency in the server by transport", ["transport"],
                buckets=LATENCY_BUCKETS, registry=r,
            ),
            websocket_connections=Gauge(
                "structrl_inference_websocket_connections", "Open openpi websocket connections", registry=r
            ),
            websocket_refused=Counter(
                "structrl_inference_websocket_refused", "Websocket handshakes refused (missing or wrong key)",
                registry=r,
            ),
            batch_rows=Histogram(
                "structrl_inference_batch_rows", "Observation rows per model forward", buckets=BATCH_BUCKETS, registry=r
            ),
            queue_wait=Histogram(
                "structrl_inference_queue_wait_seconds", "Time an /act request waited for its batch",
                buckets=LATENCY_BUCKETS, registry=r,
            ),
            model_seconds=Histogram(
                "structrl_inference_model_seconds", "Time of one model call", buckets=LATENCY_BUCKETS, registry=r
            ),
            model_calls=Counter("structrl_inference_model_calls", "Model forward passes", registry=r),
            policy_version=Gauge("structrl_inference_policy_version", "Policy version being served", registry=r),
            weight_swaps=Counter("structrl_inference_weight_swaps", "Weight versions swapped in", registry=r),
            weight_errors=Counter(
                "structrl_inference_weight_errors", "Weight loads that failed (kept the old version)", registry=r
            ),
            redis_up=Gauge("structrl_inference_redis_up", "1 if the last Redis call succeeded", registry=r),
            transitions_accepted=Counter(
                "structrl_inference_transitions_accepted", "Transitions written to a replay buffer", ["buffer"],
                registry=r,
            ),
            transitions_duplicate=Counter(
                "structrl_inference_transitions_duplicate", "Transitions skipped as already ingested", registry=r
            ),
            transitions_rejected=Counter(
                "structrl_inference_transitions_rejected", "Transitions rejected", ["reason"], registry=r
            ),
        )  # fmt: skip


AWAC_GAUGES = ("loss_q", "loss_v", "loss_actor", "q_mean", "v_mean", "target_mean", "weight_mean", "weight_max",
               "advantage_mean", "log_prob_mean", "sigma_mean")  # fmt: skip


@dataclass
class AWACMetrics:
    registry: CollectorRegistry
    critic_updates: Counter
    actor_updates: Counter
    policy_version: Gauge
    replay_size: Gauge  # labels: buffer
    replay_inserts: Gauge  # labels: buffer
    update_seconds: Histogram
    redis_retries: Counter
    stats: dict[str, Gauge]
    sample_seconds: Histogram
    replay_bytes: Gauge  # labels: buffer
    replay_capacity: Gauge  # labels: buffer
    replay_evicted: Gauge  # labels: buffer
    replay_capacity_bytes: Gauge  # labels: buffer
    redis_used_bytes: Gauge
    redis_max_bytes: Gauge
    redis_oom_refusals: Gauge
    rate_limited: Gauge  # labels: reason
    rate_limited_seconds: Counter
    samples: Gauge
    samples_per_insert: Gauge
    max_samples_per_insert: Gauge
    min_size: Gauge
    feature_cache_bytes: Gauge
    feature_cache_hits: Gauge  # labels: result (hit, miss)

    @classmethod
    def create(cls) -> AWACMetrics:
        r = CollectorRegistry()
        return cls(
            registry=r,
            critic_updates=Counter("structrl_awac_critic_updates", "Critic updates", registry=r),
            actor_updates=Counter("structrl_awac_actor_updates", "Actor updates", registry=r),
            policy_version=Gauge("structrl_awac_policy_version", "Newest published policy version", registry=r),
            replay_size=Gauge("structrl_replay_size", "Transitions stored in a replay buffer", ["buffer"], registry=r),
            replay_inserts=Gauge(
                "structrl_replay_inserts", "Transitions ever added to a replay buffer", ["buffer"], registry=r
            ),
            update_seconds=Histogram(
                "structrl_awac_update_seconds", "Time of one critic (+ actor) update", buckets=LATENCY_BUCKETS,
                registry=r,
            ),
            redis_retries=Counter(
                "structrl_awac_redis_retries", "Redis operations retried while Redis was unreachable", registry=r
            ),
            stats={k: Gauge(f"structrl_awac_{k}", f"AWAC diagnostic {k}", registry=r) for k in AWAC_GAUGES},
            sample_seconds=Histogram(
                "structrl_replay_sample_seconds", "Time of one minibatch draw from the replay", buckets=LATENCY_BUCKETS,
                registry=r,
            ),
            replay_bytes=Gauge("structrl_replay_bytes", "Bytes a replay buffer holds in Redis", ["buffer"], registry=r),
            replay_capacity=Gauge(
                "structrl_replay_capacity", "Transitions a replay buffer holds when full", ["buffer"], registry=r
            ),
            replay_evicted=Gauge(
                "structrl_replay_evicted", "Transitions a replay buffer overwrote, oldest first (inserts - capacity)",
                ["buffer"], registry=r,
            ),
            replay_capacity_bytes=Gauge(
                "structrl_replay_capacity_bytes", "Bytes a replay buffer will hold when full (at its mean so far)",
                ["buffer"], registry=r,
            ),
            redis_used_bytes=Gauge("structrl_redis_used_memory_bytes", "Redis used_memory", registry=r),
            redis_max_bytes=Gauge("structrl_redis_maxmemory_bytes", "Redis maxmemory (0: no budget)", registry=r),
            redis_oom_refusals=Gauge(
                "structrl_redis_oom_refusals", "Writes Redis refused for its memory budget since it started",
                registry=r,
            ),
            rate_limited=Gauge(
                "structrl_awac_rate_limited", "1 while the rate limiter holds the learner back, by reason",
                ["reason"], registry=r,
            ),
            rate_limited_seconds=Counter(
                "structrl_awac_rate_limited_seconds", "Time the learner waited for the rate limiter", registry=r
            ),
            samples=Gauge("structrl_awac_samples", "Replay rows drawn by the learner", registry=r),
            samples_per_insert=Gauge(
                "structrl_awac_samples_per_insert", "Rows drawn per online transition inserted", registry=r
            ),
            max_samples_per_insert=Gauge(
                "structrl_awac_max_samples_per_insert", "The rate limiter's bound on samples per insert", registry=r
            ),
            min_size=Gauge("structrl_awac_rate_limit_min_size", "Transitions stored before the first draw", registry=r),
            feature_cache_bytes=Gauge("structrl_awac_feature_cache_bytes",
                                      "Bytes of a frozen VLA's pooled features kept by transition", registry=r),
            feature_cache_hits=Gauge("structrl_awac_feature_cache_lookups",
                                     "Pooled-feature lookups since the learner started, by result", ["result"],
                                     registry=r),
        )  # fmt: skip


# The name of Ray's Prometheus service-discovery file (its dashboard writes it in the session directory).
RAY_DISCOVERY_FILE = "prom_metrics_service_discovery.json"


def write_ray_discovery(run_dir: Path) -> dict:
    """Where Prometheus finds the Ray cluster's metrics agents, written to `run_dir/ray_metrics.json`:
    the service-discovery file, this node's metrics-export port and the token file a scrape needs.

    Ray's dashboard writes the discovery file into the session directory (linked from
    /tmp/ray/); a Ray started without the dashboard (a local `structrl train`) writes none, so
    the same content, every alive node's metrics-export address under job "ray", goes to
    `run_dir/prom_metrics_service_discovery.json` instead. From Ray 2.61 the agents answer only
    requests carrying the cluster's token (RAY_AUTH_MODE=token, the default): Prometheus sends
    the file named here (`authorization: credentials_file:`).
    """
    import ray

    # the session directory has no public accessor; Ray's own discovery writer uses the same one
    session = Path(ray._private.worker.global_worker.node.get_session_dir_path())  # noqa: SLF001
    nodes = [n for n in ray.nodes() if n["Alive"]]
    here = ray.get_runtime_context().get_node_id()
    sd_file = session / RAY_DISCOVERY_FILE
    if not sd_file.exists():
        sd_file = run_dir / RAY_DISCOVERY_FILE
        targets = [f"{n['NodeManagerAddress']}:{n['MetricsExportPort']}" for n in nodes]
        tmp = sd_file.with_suffix(".tmp")
        tmp.write_text(json.dumps([{"labels": {"job": "ray"}, "targets": targets}]))
        tmp.replace(sd_file)  # atomic: Prometheus may read it at any time
    token_file = Path(os.environ.get("RAY_AUTH_TOKEN_PATH") or Path.home() / ".ray" / "auth_token")
    auth = os.environ.get("RAY_AUTH_MODE", "token") != "disabled"
    record = {
        "service_discovery_file": str(sd_file),
        "metrics_export_port": next((n["MetricsExportPort"] for n in nodes if n["NodeID"] == here), None),
        # None with auth on: the token is in RAY_AUTH_TOKEN only
        "auth_token_file": str(token_file) if auth and token_file.exists() else None,
        "metric_relabel_configs": RAY_METRIC_RELABEL,
    }
    (run_dir / "ray_metrics.json").write_text(json.dumps(record, indent=2))
    return record
