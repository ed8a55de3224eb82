#!/usr/bin/env bash
# Set up the environment (if needed) and run the whole test suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup_env.sh
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled
export PATH="$PWD/.venv/bin:$PATH"
.venv/bin/ruff check src tests benchmarks examples
exec .venv/bin/python -m pytest -q "$@"
