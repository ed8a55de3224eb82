#!/usr/bin/env bash
# Lint and run the test suite against one LeRobot release (default: the newest supported), on the CPU:
#
#   scripts/test.sh [--lerobot=VERSION] [--all | --tier=unit|integration|e2e] [pytest args...]
#
#   (default)      the unit and integration tiers (tests/tiers.py): in-process, the README's test command
#   --all          every tier, the e2e tier (real console scripts as processes) included
#   --tier=T       one tier (repeatable: --tier=unit --tier=e2e)
#   --shuffle=N    run the test modules, and the tests inside each, in a seeded random order
#   --no-lint      skip ruff (the CI lanes lint once)
#
# e.g. scripts/test.sh --lerobot=0.6.1 -k compat
#
# The environment is .venvs/lerobot-VERSION/, built (or reused) by scripts/setup_env.sh: stock LeRobot plus
# the plugin installed from its wheel, so the tests run against the non-editable install a user gets.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=lerobot_versions.sh
source scripts/lerobot_versions.sh
parse_lerobot_arg "$@"
tiers=() pytest_args=() lint=1
for a in "${REST_ARGS[@]}"; do
  case "$a" in
    --all) tiers=(unit integration e2e) ;;
    --tier=*) tiers+=("${a#--tier=}") ;;
    --no-lint) lint=0 ;;
    *) pytest_args+=("$a") ;;
  esac
done
[ ${#tiers[@]} -gt 0 ] || tiers=(unit integration)
for t in "${tiers[@]}"; do
  case "$t" in unit|integration|e2e) ;; *) echo "scripts/test.sh: --tier=$t: choose unit, integration or e2e" >&2; exit 2 ;; esac
done
marker="$(printf ' or %s' "${tiers[@]}")"; marker="${marker# or }"
./scripts/setup_env.sh --lerobot="$LEROBOT_VERSION"
VENV="$(venv_dir_for "$LEROBOT_VERSION")"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 WANDB_MODE=disabled
export PATH="$PWD/$VENV/bin:$PATH"
echo "[test] LeRobot $LEROBOT_VERSION ($VENV), tiers: $marker"
[ $lint = 0 ] || "$VENV/bin/ruff" check src tests benchmarks examples scripts
t0=$SECONDS
rc=0
"$VENV/bin/python" -m pytest -q --durations=30 -m "$marker" "${pytest_args[@]}" || rc=$?
echo "[test] LeRobot $LEROBOT_VERSION, tiers $marker: exit $rc in $((SECONDS - t0)) s"
# pytest's 5 (no test collected) is a failure here too: a tier that selects nothing is a broken selection.
exit $rc
