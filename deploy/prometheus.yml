# Prometheus for the StructRL stack (docker-compose.yml mounts this file).
# - the inference server: a fixed target (service name on the compose network);
# - a training run's learner and rollout actors: file-based discovery from the
#   prometheus_targets.json every run writes into its run directory (runs/ is mounted at /runs;
#   Prometheus globs only a path's last segment, so the compose run's directory is named).
#   Those targets are host:port pairs as each actor sees them: reachable when Prometheus runs
#   on the same host as the actors (`structrl stack up`), not across containers.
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

  - job_name: structrl-train
    file_sd_configs:
      - files: ["/runs/compose/train/structrl-PushCube-v1-s0/prometheus_targets.json"]
        refresh_interval: 15s
