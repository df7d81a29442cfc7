# GPU reservations for docker-compose.yml (NVIDIA Container Toolkit on the host):
#   docker compose -f docker-compose.yml -f deploy/docker-compose.gpu.yml up
# The learner actor and the inference server then see one GPU each; `structrl serve --device auto`
# and the learner pick CUDA when it is present.
services:
  inference:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
  ray-worker:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
