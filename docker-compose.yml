# The StructRL stack on one host: Redis (persistent), a Ray head and workers, the trainer that
# drives a run on that cluster, the inference server following that run's weights, Prometheus
# scraping them (the training actors through Ray's metrics agents) and Grafana with the
# dashboards of deploy/grafana. `docker compose up` starts it; the trainer runs `structrl train`
# against the Ray head with REDIS_URL pointing at the redis service. With an NVIDIA GPU, add
# the GPU reservations: `docker compose -f docker-compose.yml -f deploy/docker-compose.gpu.yml up`.
# CI validates this file with `docker-compose config` (tests/test_deploy.py).
#
# Secrets: `bash scripts/compose_secrets.sh` writes them once into .env (read by compose from
# this directory) and the token files in deploy/secrets/; until then every command here stops
# with a message naming that script. They reach the containers as environment and a compose secret,
# never through the image or git (.gitignore, .dockerignore).

x-structrl: &structrl
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: structrl:latest
  shm_size: "2gb"
  volumes:
    - ./runs:/app/runs
    - ./data:/app/data
  environment: &ray-env
    REDIS_URL: redis://redis:6379/0
    # Ray clusters require token authentication (Ray >= 2.61): every node and the driver share one secret
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: "${RAY_AUTH_TOKEN:?RAY_AUTH_TOKEN is not set - run `bash scripts/compose_secrets.sh` first (writes .env)}"

services:
  redis:
    image: redis:7
    # a memory budget with noeviction: past it Redis refuses writes (counted in INFO errorstats)
    # instead of evicting replay transitions or weight versions; REDIS_MAXMEMORY overrides it
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec",
              "--maxmemory", "${REDIS_MAXMEMORY:-2gb}", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    ports:
      - "127.0.0.1:6380:6379"
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10

  ray-head:
    <<: *structrl
    # the training actors' metrics leave through Ray's metrics agent on each node (port 8080); the
    # head's dashboard lists the nodes in /tmp/ray/prom_metrics_service_discovery.json, which
    # Prometheus reads from the shared volume
    command: ["ray", "start", "--head", "--block", "--port=6379", "--dashboard-host=0.0.0.0", "--num-cpus=1",
              "--metrics-export-port=8080"]
    volumes:
      - ./runs:/app/runs
      - ./data:/app/data
      - ray-head-tmp:/tmp/ray
    ports:
      - "127.0.0.1:8265:8265"

  ray-worker:
    <<: *structrl
    command: ["ray", "start", "--block", "--address=ray-head:6379", "--metrics-export-port=8080"]
    depends_on: [ray-head]
    deploy:
      replicas: 2

  learner:
    # the run's driver: creates the learner actor (on a GPU node when there is one), the rollout
    # actors and the evaluator on the cluster
    <<: *structrl
    command: >
      bash -c "structrl demos --task PushCube-v1 --n 10 --out data/demos/compose &&
               structrl sft --demos data/demos/compose --out-dir runs/compose/sft --steps 2000 &&
               structrl train --checkpoint runs/compose/sft/checkpoints/latest --out-dir runs/compose/train"
    environment:
      <<: *ray-env
      RAY_ADDRESS: ray-head:6379
    depends_on:
      redis:
        condition: service_healthy
      ray-head:
        condition: service_started

  inference:
    # POST /act and /transitions for robots and external simulators; follows the training run's
    # weight store (swapping versions between batches) and writes transitions to its replay
    # buffers. Every endpoint but the probes (/metrics included) needs STRUCTRL_API_TOKEN as a
    # bearer token.
    <<: *structrl
    command: ["structrl", "serve", "--run", "structrl-PushCube-v1-s0", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      REDIS_URL: redis://redis:6379/0
      STRUCTRL_API_TOKEN: "${STRUCTRL_API_TOKEN:?STRUCTRL_API_TOKEN is not set - run `bash scripts/compose_secrets.sh` first (writes .env)}"
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      retries: 5

  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
      - ray-head-tmp:/tmp/ray:ro  # Ray's service-discovery file (and the session it links to)
    # the tokens of the inference server's /metrics and of Ray's metrics agents
    # (deploy/prometheus.yml: credentials_file)
    secrets: [structrl_api_token, ray_auth_token]
    ports:
      - "127.0.0.1:9090:9090"
    depends_on: [inference, ray-head]

  grafana:
    # dashboards for a training run, the inference server and the replay buffers, provisioned
    # from deploy/grafana (Prometheus datasource included)
    image: grafana/grafana:11.1.0
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on: [prometheus]

volumes:
  redis-data:
  prometheus-data:
  ray-head-tmp:

secrets:
  ray_auth_token:
    file: "${RAY_AUTH_TOKEN_FILE:?RAY_AUTH_TOKEN_FILE is not set - run `bash scripts/compose_secrets.sh` first (writes .env)}"
  structrl_api_token:
    file: "${STRUCTRL_API_TOKEN_FILE:?STRUCTRL_API_TOKEN_FILE is not set - run `bash scripts/compose_secrets.sh` first (writes .env)}"
