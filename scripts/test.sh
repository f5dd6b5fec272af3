#!/usr/bin/env bash
# The test suite, after setting up .venv, on two worker processes:
#   bash scripts/test.sh            the full suite (what CI runs)
#   bash scripts/test.sh --quick    without the checks marked slow (the edit-test loop)
#   bash scripts/test.sh --long     only the checks marked long (many minutes; e.g. 5M adversarial lane-steps)
# Further arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
marker=()
if [ "${1:-}" = "--quick" ]; then
    shift
    marker=(-m "not slow")
elif [ "${1:-}" = "--long" ]; then
    shift
    marker=(--long)
fi
exec .venv/bin/python -m pytest -q -n "${SAFE_RL_TEST_WORKERS:-2}" --dist worksteal "${marker[@]}" "$@"
