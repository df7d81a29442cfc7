# Prometheus for the StructRL stack (docker-compose.yml mounts this file).
# - the inference server: a fixed target (service name on the compose network);
# - a training run's learner, rollout actors and evaluation: their ray.util.metrics series, exported
#   by every Ray node's metrics agent on its metrics-export port (8080 in the compose file). The
#   Ray head's dashboard lists the nodes in Ray's service-discovery file (its /tmp/ray is shared
#   with this container); the agents need the cluster's token (RAY_AUTH_TOKEN, from 2.61 on).
#   Ray exports a metric `structrl_x` as `ray_structrl_x_1`: the relabelling gives back the names
#   the dashboards read (services/metrics.py RAY_METRIC_RELABEL). Ray's own series stay as they
#   are, for Ray's dashboards.
# The server guards /metrics like every non-probe endpoint: Prometheus sends its token
# (STRUCTRL_API_TOKEN) from the compose secret that scripts/compose_secrets.sh writes.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: structrl-inference
    metrics_path: /metrics
    static_configs:
      - targets: ["inference:8000"]
    authorization:
      type: Bearer
      credentials_file: /run/secrets/structrl_api_token

  - job_name: ray
    file_sd_configs:
      - files: ["/tmp/ray/prom_metrics_service_discovery.json"]
        refresh_interval: 15s
    authorization:
      type: Bearer
      credentials_file: /run/secrets/ray_auth_token
    metric_relabel_configs:
      - source_labels: [__name__]
        regex: "ray_(structrl_.+?)(?:_1)?(_total|_bucket|_sum|_count)?"
        target_label: __name__
        replacement: "${1}${2}"
