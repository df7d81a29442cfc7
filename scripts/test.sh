#!/usr/bin/env bash
# The README's second command: set up, then run the test suite. Extra arguments go to pytest.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh
.venv/bin/ruff check .
# The slower end-to-end tests (marked slow) are left out, unless STRUCTRL_TEST_ALL=1 (which .ci/run
# sets) or the arguments select them (a later -m replaces this one).
if [ "${STRUCTRL_TEST_ALL:-0}" = 1 ]; then
  exec .venv/bin/python -m pytest "$@"
fi
exec .venv/bin/python -m pytest -m "not slow" "$@"
