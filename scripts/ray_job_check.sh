#!/usr/bin/env bash
# Runs `structrl train` through `ray job submit` against a local `ray start --head` cluster:
# the same path as a real cluster (KubeRay RayJob, or `ray job submit --address ...`).
# Usage: bash scripts/ray_job_check.sh CHECKPOINT [extra structrl train args]
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
CKPT=${1:?usage: ray_job_check.sh CHECKPOINT [train args]}
shift
RAY=.venv/bin/ray
free_port() { .venv/bin/python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
GCS=$(free_port); DASH=$(free_port)
TMP=$(mktemp -d /tmp/structrl-ray.XXXXXX)
cleanup() { $RAY stop --force >/dev/null 2>&1 || true; rm -rf "$TMP"; }
trap cleanup EXIT
$RAY start --head --node-ip-address=127.0.0.1 --port="$GCS" --dashboard-host=127.0.0.1 --dashboard-port="$DASH" \
  --num-cpus=2 --include-dashboard=true --temp-dir="$TMP" --disable-usage-stats >/dev/null
$RAY job submit --address "http://127.0.0.1:$DASH" -- "$ROOT/.venv/bin/structrl" train --checkpoint "$CKPT" "$@"
