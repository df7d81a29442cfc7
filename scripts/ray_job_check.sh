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
# every port this cluster listens on is a free one: another Ray on the machine (a local
# `ray.init()` of a training run, say) may hold the defaults, and the job agent then never comes up
AGENT_HTTP=$(free_port); AGENT_GRPC=$(free_port); METRICS=$(free_port); RUNTIME_ENV=$(free_port); CLIENT=$(free_port)
TMP=$(mktemp -d /tmp/structrl-ray.XXXXXX)
# Ray >= 2.61 requires token authentication on every cluster: this one gets its own random
# token, which `ray start`, `ray job submit` and the job inherit through the environment.
export RAY_AUTH_MODE=token
RAY_AUTH_TOKEN=$(.venv/bin/python -c 'import secrets; print(secrets.token_hex(32))')
export RAY_AUTH_TOKEN
# Stop only this cluster's processes (`ray stop` would stop every Ray on the machine): all of
# them carry the temporary directory in their command lines.
cleanup() {
  pkill -TERM -f -- "$TMP" 2>/dev/null || true; sleep 2; pkill -KILL -f -- "$TMP" 2>/dev/null || true
  rm -rf "$TMP"
}
trap cleanup EXIT
$RAY start --head --node-ip-address=127.0.0.1 --port="$GCS" --dashboard-host=127.0.0.1 --dashboard-port="$DASH" \
  --dashboard-agent-listen-port="$AGENT_HTTP" --dashboard-agent-grpc-port="$AGENT_GRPC" \
  --metrics-export-port="$METRICS" --runtime-env-agent-port="$RUNTIME_ENV" --ray-client-server-port="$CLIENT" \
  --num-cpus=2 --include-dashboard=true --temp-dir="$TMP" --disable-usage-stats >/dev/null
# the job agent comes up a few seconds after `ray start` returns
for _ in $(seq 60); do
  $RAY job list --address "http://127.0.0.1:$DASH" >/dev/null 2>&1 && break
  sleep 1
done
for attempt in $(seq 30); do
  JOB="structrl-train-${TMP##*.}-$attempt"
  if out=$($RAY job submit --address "http://127.0.0.1:$DASH" --submission-id "$JOB" -- "$ROOT/.venv/bin/structrl" train --checkpoint "$CKPT" "$@" 2>&1); then
    printf '%s\n' "$out"
    # the job as the cluster recorded it, read back through the job API (one JSON line)
    .venv/bin/python -c 'import json, sys; from ray.job_submission import JobSubmissionClient
info = JobSubmissionClient(sys.argv[1]).get_job_info(sys.argv[2])
print("recorded job:", json.dumps({"submission_id": info.submission_id, "status": info.status.value,
                                   "entrypoint": info.entrypoint, "message": info.message}))' \
      "http://127.0.0.1:$DASH" "$JOB"
    exit 0
  fi
  printf '%s\n' "$out"
  grep -q "No available agent" <<<"$out" || exit 1
  echo "job agent not ready (attempt $attempt); retrying" >&2
  sleep 5
done
exit 1
