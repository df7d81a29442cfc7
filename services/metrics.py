"""Prometheus metrics shared by the services. Each process builds its own `CollectorRegistry`
(no module-level registry) and serves it on a port of its choosing."""

from __future__ import annotations

from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server


def serve(registry: CollectorRegistry, *, host: str = "127.0.0.1", port: int = 0) -> int:
    """Serve `registry` over HTTP; returns the bound port (a free one when port=0)."""
    server, _ = start_http_server(port, addr=host, registry=registry)
    return server.server_port


@dataclass
class RolloutMetrics:
    registry: CollectorRegistry
    env_steps: Counter
    episodes: Counter
    successes: Counter
    segments: Counter
    policy_version: Gauge
    steps_per_second: Gauge
    segment_seconds: Histogram
    redis_retries: Counter

    @classmethod
    def create(cls, worker: str) -> RolloutMetrics:
        r = CollectorRegistry()
        labels = {"worker": worker}
        return cls(
            registry=r,
            env_steps=Counter("structrl_rollout_env_steps", "Env steps executed", ["worker"], registry=r).labels(
                **labels
            ),
            episodes=Counter("structrl_rollout_episodes", "Episodes finished", ["worker"], registry=r).labels(**labels),
            successes=Counter("structrl_rollout_successes", "Successful episodes", ["worker"], registry=r).labels(
                **labels
            ),
            segments=Counter("structrl_rollout_segments", "Segments pushed", ["worker"], registry=r).labels(**labels),
            policy_version=Gauge(
                "structrl_rollout_policy_version", "Policy version acting", ["worker"], registry=r
            ).labels(**labels),
            steps_per_second=Gauge(
                "structrl_rollout_env_steps_per_second", "Env steps/s of the last segment", ["worker"], registry=r
            ).labels(**labels),
            segment_seconds=Histogram(
                "structrl_rollout_segment_seconds", "Time to collect a segment", ["worker"], registry=r
            ).labels(**labels),
            redis_retries=Counter(
                "structrl_rollout_redis_retries",
                "Redis operations retried while Redis was unreachable",
                ["worker"],
                registry=r,
            ).labels(**labels),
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
    updates: Counter
    policy_version: Gauge
    queue_depth: Gauge
    stale_dropped: Gauge
    staleness: Gauge
    update_seconds: Histogram
    env_steps: Counter
    success_rate: Gauge
    eval_success: Gauge
    redis_retries: Counter
    stats: dict[str, Gauge]

    @classmethod
    def create(cls) -> LearnerMetrics:
        r = CollectorRegistry()
        return cls(
            registry=r,
            updates=Counter("structrl_learner_updates", "PPO updates", registry=r),
            policy_version=Gauge("structrl_learner_policy_version", "Newest published policy version", registry=r),
            queue_depth=Gauge("structrl_rollout_queue_depth", "Segments waiting in the rollout queue", registry=r),
            stale_dropped=Gauge("structrl_rollout_stale_dropped", "Segments dropped as too stale", registry=r),
            staleness=Gauge("structrl_learner_batch_staleness", "Mean version lag of consumed segments", registry=r),
            update_seconds=Histogram("structrl_learner_update_seconds", "Time of one PPO update", registry=r),
            env_steps=Counter("structrl_learner_env_steps", "Env steps consumed by the learner", registry=r),
            success_rate=Gauge(
                "structrl_train_success_rate", "Success rate of episodes in the last update", registry=r
            ),
            eval_success=Gauge(
                "structrl_eval_success_rate", "Success at end on the fixed evaluation seeds", registry=r
            ),
            redis_retries=Counter(
                "structrl_learner_redis_retries", "Redis operations retried while Redis was unreachable", registry=r
            ),
            stats={k: Gauge(f"structrl_learner_{k}", f"PPO diagnostic {k}", registry=r) for k in LEARNER_GAUGES},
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
        )  # fmt: skip
