#!/usr/bin/env bash
# One idempotent set-up for both README commands: system packages, a virtual environment,
# torch (the CPU build where there is no GPU), and the project in editable mode.
# A second run checks stamps and returns in seconds.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${STRUCTRL_VENV:-$ROOT/.venv}
PYTHON=${STRUCTRL_PYTHON:-python3.11}
TORCH_SPEC=${STRUCTRL_TORCH:-torch==2.13.0}
log() { printf '[setup] %s\n' "$*" >&2; }

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else return 1; fi; }

mesa_major() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/'; }

# Debian 12's Mesa 22 lavapipe is rejected by SAPIEN; Mesa from <codename>-backports works.
# The backports source is derived from the machine's own apt source, so no mirror is hard-coded.
add_backports() {
  local codename src uris
  codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  [ -n "$codename" ] || return 1
  [ -f /etc/apt/sources.list.d/structrl-backports.sources ] && return 0
  src=/etc/apt/sources.list.d/debian.sources
  if [ -f "$src" ]; then
    uris=$(awk -v c="$codename" '/^URIs:/{u=$2} /^Suites:/{for(i=2;i<=NF;i++) if($i==c){print u; exit}}' "$src")
  elif [ -f /etc/apt/sources.list ]; then
    uris=$(awk -v c="$codename" '$1=="deb" && $3==c {print $2; exit}' /etc/apt/sources.list)
  fi
  [ -n "${uris:-}" ] || { log "no apt source for $codename found; skipping backports"; return 1; }
  as_root tee /etc/apt/sources.list.d/structrl-backports.sources >/dev/null <<SRC
Types: deb
URIs: $uris
Suites: $codename-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
}

system_packages() {
  command -v apt-get >/dev/null || { log "not a Debian system: install Vulkan (Mesa >= 23) and redis-server yourself"; return 0; }
  local need=0 major
  major=$(mesa_major || true)
  if [ -z "$major" ] || [ "$major" -lt 23 ]; then need=1; fi
  command -v redis-server >/dev/null || need=1
  command -v docker-compose >/dev/null || need=1
  command -v prometheus >/dev/null || need=1
  [ "$need" = 1 ] || return 0
  log "installing system packages (Mesa Vulkan from backports, redis-server, docker-compose, prometheus)"
  local bp=""
  if add_backports; then bp="-t $(. /etc/os-release && echo "$VERSION_CODENAME")-backports"; fi
  as_root apt-get update -qq
  # shellcheck disable=SC2086
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq $bp mesa-vulkan-drivers libvulkan1 >/dev/null
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq redis-server libegl1 libgl1 >/dev/null
  # Debian's docker-compose validates docker-compose.yml (`docker-compose config`) with no engine
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq --no-install-recommends docker-compose >/dev/null
  # Prometheus for `structrl stack up` on machines without Docker (started by the stack, not as a service)
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq --no-install-recommends prometheus >/dev/null
}

# This machine's pip config lists local package folders that pip warns about per package.
pip_install() { "$VENV/bin/python" -m pip install -q "$@" 2> >(grep -v "^WARNING: Location" >&2); }

python_env() {
  local stamp="$VENV/.structrl-stamp" want
  want=$(cat "$ROOT/pyproject.toml" "$0" | sha256sum | cut -c1-16)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VENV/bin/python" -c 'import structrl, services' 2>/dev/null; then
    return 0
  fi
  [ -x "$VENV/bin/python" ] || { log "creating $VENV"; "$PYTHON" -m venv "$VENV"; }
  pip_install --upgrade pip setuptools wheel
  if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
    log "installing $TORCH_SPEC"
    pip_install "$TORCH_SPEC"
  fi
  log "installing the project (editable, with dev extras)"
  pip_install -e "$ROOT[dev]"
  echo "$want" > "$stamp"
}

system_packages
python_env
log "ready: $VENV"
