#!/usr/bin/env bash
# The main job, after setting up .venv: the paper's reproduction (Table 1, Figures 2-4).
#   bash scripts/main.sh [OUT_DIR] [extra safe-rl reproduce flags, e.g. --quick or --resume]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-out/reproduction}
shift || true
exec .venv/bin/safe-rl reproduce --config configs/table1.yaml --out "$OUT" "$@"
