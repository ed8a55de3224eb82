# LeRobot releases the plugin supports and tests (sourced by setup_env.sh, test.sh, demo.sh and .ci/run).
# Oldest first; the last one is the default of every script. Keep in step with pyproject.toml's
# `lerobot>=...,<...` range, compat.SUPPORTED_LEROBOT and the matrix in .github/workflows/ci.yml.
SUPPORTED_LEROBOT_VERSIONS=(0.6.1 0.7.1)
NEWEST_LEROBOT="${SUPPORTED_LEROBOT_VERSIONS[${#SUPPORTED_LEROBOT_VERSIONS[@]}-1]}"
# The LeRobot extras a user of this plugin has (the stock install the plugin goes into).
LEROBOT_EXTRAS="dataset,training,diffusion"

# parse_lerobot_arg ARGS... : sets LEROBOT_VERSION (default: newest) and REST_ARGS (everything else).
parse_lerobot_arg() {
  LEROBOT_VERSION="${LEROBOT_VERSION:-$NEWEST_LEROBOT}"
  REST_ARGS=()
  while [ $# -gt 0 ]; do
    case "$1" in
      --lerobot=*) LEROBOT_VERSION="${1#--lerobot=}" ;;
      --lerobot) shift; LEROBOT_VERSION="${1:?--lerobot needs a version, e.g. --lerobot=0.6.1}" ;;
      *) REST_ARGS+=("$1") ;;
    esac
    shift
  done
}

venv_dir_for() { echo ".venvs/lerobot-$1"; }
