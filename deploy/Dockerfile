# StructRL image: the project with its virtual environment, Mesa's Vulkan (lavapipe) for SAPIEN,
# and Ray. The same image runs the Ray head, Ray workers, the trainer and the inference server.
FROM python:3.11-slim-bookworm

ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 STRUCTRL_VENV=/opt/venv PATH=/opt/venv/bin:$PATH
WORKDIR /app
# scripts/setup.sh derives the backports suite from the image's own apt source and installs
# Mesa >= 23 (Debian 12's Mesa 22 lavapipe is rejected by SAPIEN) and redis-server.
COPY pyproject.toml README.md ./
COPY scripts ./scripts
COPY structrl ./structrl
COPY services ./services
ARG STRUCTRL_TORCH="torch==2.13.0"
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends ca-certificates git \
    && STRUCTRL_TORCH="$STRUCTRL_TORCH" STRUCTRL_PYTHON=python3.11 bash scripts/setup.sh \
    && rm -rf /var/lib/apt/lists/*
EXPOSE 8000 8265 6379 10001
CMD ["structrl", "--help"]
