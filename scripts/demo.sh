#!/usr/bin/env bash
# Set up the environment (if needed) and run the main job: RandER vs AnchorER on a fetch_goals sequence,
# on the newest supported LeRobot. Extra arguments go to examples/demo.py (e.g. --quick for a 2-minute
# smoke run, --out DIR); --lerobot=VERSION picks another supported LeRobot.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=lerobot_versions.sh
source scripts/lerobot_versions.sh
parse_lerobot_arg "$@"
./scripts/setup_env.sh --lerobot="$LEROBOT_VERSION"
VENV="$(venv_dir_for "$LEROBOT_VERSION")"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled
export PATH="$PWD/$VENV/bin:$PATH"
exec "$VENV/bin/python" examples/demo.py "${REST_ARGS[@]}"
