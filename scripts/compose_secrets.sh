#!/usr/bin/env bash
# Writes the secrets `docker compose up` reads, once: `.env` (RAY_AUTH_TOKEN, the Ray cluster's
# shared token; STRUCTRL_API_TOKEN, the inference server's bearer token; the paths of their
# files) and the two token files Prometheus authenticates its scrapes with: the server's
# /metrics (deploy/secrets/api_token) and the Ray nodes' metrics agents
# (deploy/secrets/ray_auth_token). A value or file that exists is kept, so running this again
# changes nothing and never rotates a token under a running stack; a missing one gets a fresh
# random value.
#
#   bash scripts/compose_secrets.sh [DIR]    # DIR: where docker-compose.yml is (default: this checkout)
#
# Both are in .gitignore and .dockerignore: they reach the containers only through the compose
# file (environment, secrets), never git or the image.
set -euo pipefail

root="${1:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}"
env_file="$root/.env"

fresh() { od -An -N32 -tx1 /dev/urandom | tr -d ' \n'; }
# the value of KEY in .env, empty when absent
get() { [[ -f "$env_file" ]] && sed -n "s/^$1=//p" "$env_file" | tail -n 1 || true; }
add() {
  printf '%s=%s\n' "$1" "$2" >>"$env_file"
  echo "compose_secrets: $1 written to $env_file"
}

# token VAR FILE_VAR DEFAULT_PATH: VAR in .env and its value in the file FILE_VAR names
token() {
  local var="$1" file_var="$2" value file
  [[ -n "$(get "$file_var")" ]] || add "$file_var" "$3"
  file="$(get "$file_var")"
  [[ "$file" = /* ]] || file="$root/${file#./}"
  value="$(get "$var")"
  if [[ -z "$value" ]]; then
    # an existing file is the token Prometheus already uses: the service gets the same one
    if [[ -s "$file" ]]; then value="$(tr -d '\n' <"$file")"; else value="$(fresh)"; fi
    add "$var" "$value"
  fi
  if [[ ! -s "$file" ]]; then
    mkdir -p "$(dirname "$file")"
    # The directory keeps other users of this host out; the file itself is world-readable because
    # compose bind-mounts it as is (no uid/mode outside swarm) and Prometheus runs as `nobody`.
    chmod 700 "$(dirname "$file")"
    (umask 022 && printf '%s' "$value" >"$file")
    echo "compose_secrets: $var for Prometheus written to $file"
  elif [[ "$(tr -d '\n' <"$file")" != "$value" ]]; then
    echo "compose_secrets: warning: $file and $var in $env_file differ;" \
      "Prometheus's scrapes will be refused (401) until they agree" >&2
  fi
}

umask 077  # .env: readable by its owner only
touch "$env_file"
token RAY_AUTH_TOKEN RAY_AUTH_TOKEN_FILE ./deploy/secrets/ray_auth_token
token STRUCTRL_API_TOKEN STRUCTRL_API_TOKEN_FILE ./deploy/secrets/api_token
echo "compose_secrets: ready; start the stack with: docker compose up"
