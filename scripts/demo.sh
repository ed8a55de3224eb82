#!/usr/bin/env bash
# Set up the environment (if needed) and run the main job: RandER vs AnchorER on a fetch_goals sequence.
# Extra arguments go to examples/demo.py (e.g. --quick for a 2-minute smoke run, --out DIR).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup_env.sh
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled
export PATH="$PWD/.venv/bin:$PATH"
exec .venv/bin/python examples/demo.py "$@"
