#!/usr/bin/env bash
# Writes the secrets `docker compose up` reads, once: `.env` (RAY_AUTH_TOKEN, the Ray cluster's
# shared token; STRUCTRL_API_TOKEN, the inference server's bearer token; STRUCTRL_API_TOKEN_FILE)
# and the file holding the API token for Prometheus (deploy/secrets/api_token), which
# authenticates its scrapes of the server's /metrics with it. A value or file that exists is
# kept, so running this again changes nothing and never rotates a token under a running stack;
# a missing one gets a fresh random value.
#
#   bash scripts/compose_secrets.sh [DIR]    # DIR: where docker-compose.yml is (default: this checkout)
#
# Both files are in .gitignore and .dockerignore: they reach the containers only through the
# compose file (environment, secrets), never git or the image.
set -euo pipefail

root="${1:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}"
env_file="$root/.env"
token_rel="./deploy/secrets/api_token"

fresh() { od -An -N32 -tx1 /dev/urandom | tr -d ' \n'; }
# the value of KEY in .env, empty when absent
get() { [[ -f "$env_file" ]] && sed -n "s/^$1=//p" "$env_file" | tail -n 1 || true; }
add() {
  printf '%s=%s\n' "$1" "$2" >>"$env_file"
  echo "compose_secrets: $1 written to $env_file"
}

umask 077  # .env: readable by its owner only
touch "$env_file"

[[ -n "$(get RAY_AUTH_TOKEN)" ]] || add RAY_AUTH_TOKEN "$(fresh)"
[[ -n "$(get STRUCTRL_API_TOKEN_FILE)" ]] || add STRUCTRL_API_TOKEN_FILE "$token_rel"
token_file="$(get STRUCTRL_API_TOKEN_FILE)"
[[ "$token_file" = /* ]] || token_file="$root/${token_file#./}"

api_token="$(get STRUCTRL_API_TOKEN)"
if [[ -z "$api_token" ]]; then
  # an existing token file is the token Prometheus already uses: the server gets the same one
  if [[ -s "$token_file" ]]; then api_token="$(tr -d '\n' <"$token_file")"; else api_token="$(fresh)"; fi
  add STRUCTRL_API_TOKEN "$api_token"
fi

if [[ ! -s "$token_file" ]]; then
  mkdir -p "$(dirname "$token_file")"
  # The directory keeps other users of this host out; the file itself is world-readable because
  # compose bind-mounts it as is (no uid/mode outside swarm) and Prometheus runs as `nobody`.
  chmod 700 "$(dirname "$token_file")"
  (umask 022 && printf '%s' "$api_token" >"$token_file")
  echo "compose_secrets: the API token for Prometheus written to $token_file"
elif [[ "$(tr -d '\n' <"$token_file")" != "$api_token" ]]; then
  echo "compose_secrets: warning: $token_file and STRUCTRL_API_TOKEN in $env_file differ;" \
    "Prometheus's scrapes of /metrics will be refused (401) until they agree" >&2
fi
echo "compose_secrets: ready; start the stack with: docker compose up"
