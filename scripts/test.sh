#!/usr/bin/env bash
# The README's second command: set up, then run the test suite. Extra arguments go to pytest.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh
.venv/bin/ruff check .
# The slower end-to-end tests (marked slow) are left out unless the arguments select them: a
# later -m replaces this one, so `bash scripts/test.sh -m "slow or not slow"` (what CI runs) runs all.
exec .venv/bin/python -m pytest -m "not slow" "$@"
