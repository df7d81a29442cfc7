# The StructRL stack on one host: Redis (persistent), a Ray head and workers, and the trainer
# that drives a run on that cluster. `docker compose up` starts it; the trainer runs
# `structrl train` against the Ray head with REDIS_URL pointing at the redis service.
name: structrl

x-structrl: &structrl
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: structrl:latest
  shm_size: "2gb"
  volumes:
    - ./runs:/app/runs
    - ./data:/app/data
  environment:
    REDIS_URL: redis://redis:6379/0

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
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
    command: ["ray", "start", "--head", "--block", "--port=6379", "--dashboard-host=0.0.0.0", "--num-cpus=1"]
    ports:
      - "127.0.0.1:8265:8265"

  ray-worker:
    <<: *structrl
    command: ["ray", "start", "--block", "--address=ray-head:6379"]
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
      REDIS_URL: redis://redis:6379/0
      RAY_ADDRESS: ray-head:6379
    depends_on:
      redis:
        condition: service_healthy
      ray-head:
        condition: service_started

volumes:
  redis-data:
