#!/usr/bin/env bash
# Set up the environment (if needed) and run the main job on the newest supported LeRobot: one fetch_goals
# sequence trained three ways side by side (sequential fine-tuning, RandER, AnchorER; docs/demo.md).
# Extra arguments go to examples/demo.py (e.g. --quick for a smoke run of the same code path, --out DIR);
# --lerobot=VERSION picks another supported LeRobot.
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
