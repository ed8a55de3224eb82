#!/usr/bin/env bash
# Lint and run the test suite against one LeRobot release (default: the newest supported), on the CPU:
#
#   scripts/test.sh [--lerobot=VERSION] [pytest args...]      e.g. scripts/test.sh --lerobot=0.6.1 -k compat
#
# The environment is .venvs/lerobot-VERSION/, built (or reused) by scripts/setup_env.sh: stock LeRobot plus
# the plugin installed from its wheel, so the tests run against the non-editable install a user gets.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=lerobot_versions.sh
source scripts/lerobot_versions.sh
parse_lerobot_arg "$@"
./scripts/setup_env.sh --lerobot="$LEROBOT_VERSION"
VENV="$(venv_dir_for "$LEROBOT_VERSION")"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled
export PATH="$PWD/$VENV/bin:$PATH"
echo "[test] LeRobot $LEROBOT_VERSION ($VENV)"
"$VENV/bin/ruff" check src tests benchmarks examples scripts
exec "$VENV/bin/python" -m pytest -q --durations=30 "${REST_ARGS[@]}"
