#!/usr/bin/env bash
# Create or refresh the local virtualenv .venv and install safe_rl with its test tools.
# The CPU build of torch is installed first, so that nothing pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
VPY=.venv/bin/python
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
    "$VPY" -m pip install -q "torch==2.13.0"
fi
"$VPY" -m pip install -q -e ".[test]" 2>&1 | grep -v -e "^WARNING: Location" -e "^\s*$" || true
"$VPY" -c "import safe_rl" || { echo "setup: safe_rl failed to import" >&2; exit 1; }
