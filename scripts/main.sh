#!/usr/bin/env bash
# The main job, after setting up .venv: bash scripts/main.sh [OUT_DIR]
# For now: the constant-w base controller (w = u_max) from the start state, with a plot.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-out}
mkdir -p "$OUT"
exec .venv/bin/safe-rl evaluate --system pendulum --w 0.225 --plot "$OUT/evaluate_pendulum.png"
