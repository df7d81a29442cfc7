#!/usr/bin/env bash
# The README's first command: set up, then run the main job on embedded defaults.
# Extra arguments go to `structrl quickstart` (see `structrl quickstart --help`).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh
exec .venv/bin/structrl quickstart "$@"
