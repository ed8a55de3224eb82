#!/usr/bin/env bash
# Build (or reuse) the test environment for one LeRobot release, the way a user installs the plugin:
#
#   scripts/setup_env.sh [--lerobot=VERSION]        (default: the newest supported release)
#
# 1. a fresh venv .venvs/lerobot-VERSION/ with stock `lerobot[dataset,training,diffusion]==VERSION` only;
#    `pip freeze` -> freeze-stock.txt;
# 2. the plugin built as a WHEEL; `pip install --dry-run` of it with the [all] extra must not plan to touch
#    any installed package (LeRobot, torch, huggingface-hub, ...): dry-run.json, checked;
# 3. the wheel installed non-editable with [all]; `pip freeze` -> freeze-plugin.txt; FAILS if anything that
#    was installed in step 1 was upgraded, downgraded or removed (new packages are fine).
#
# Cached: the venv is rebuilt only when pyproject.toml, these scripts or VERSION change (.deps-hash); when only
# src/ changed, the wheel is rebuilt and reinstalled with --no-deps --force-reinstall (.src-hash).
# Never touches .venv/ (a developer's own environment).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=lerobot_versions.sh
source scripts/lerobot_versions.sh
parse_lerobot_arg "$@"
if [ ${#REST_ARGS[@]} -gt 0 ]; then
  echo "usage: scripts/setup_env.sh [--lerobot=VERSION]   (supported: ${SUPPORTED_LEROBOT_VERSIONS[*]})" >&2
  exit 2
fi
supported=0
for v in "${SUPPORTED_LEROBOT_VERSIONS[@]}"; do [ "$v" = "$LEROBOT_VERSION" ] && supported=1; done
[ $supported = 1 ] || echo "[setup] WARNING: LeRobot $LEROBOT_VERSION is not one of the tested releases (${SUPPORTED_LEROBOT_VERSIONS[*]})" >&2
VENV="$(venv_dir_for "$LEROBOT_VERSION")"
log() { echo "[setup lerobot-$LEROBOT_VERSION] $*"; }

# shellcheck source=find_python.sh
source scripts/find_python.sh

hash_deps() {
  { sha256sum pyproject.toml scripts/setup_env.sh scripts/check_freeze.py scripts/lerobot_versions.sh; echo "lerobot==$LEROBOT_VERSION"; } \
    | sha256sum | cut -d' ' -f1
}
hash_src() {
  find src -type f ! -name '*.pyc' ! -path '*/__pycache__/*' ! -path '*.egg-info/*' -print0 | LC_ALL=C sort -z \
    | xargs -0 sha256sum | sha256sum | cut -d' ' -f1
}

# (The grep drops a warning that some machines' pip configuration prints once per package.)
PIP() { "$VENV/bin/python" -m pip "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2); }

build_wheel() {
  rm -rf "$VENV/wheel"
  # pip builds the wheel in the source tree (build/, *.egg-info): one build at a time across releases.
  mkdir -p .venvs
  if command -v flock >/dev/null 2>&1; then
    flock .venvs/.wheel-build.lock "$VENV/bin/python" -m pip wheel -q --no-deps -w "$VENV/wheel" . \
      > /dev/null 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
  else
    PIP wheel -q --no-deps -w "$VENV/wheel" . >/dev/null
  fi
  WHEEL="$(ls "$VENV"/wheel/lerobot_policy_anchors-*.whl)"
  log "built $(basename "$WHEEL")"
}

smoke() {
  # Run outside the repository so that `import lerobot_anchors` can only find the installed wheel.
  (cd "$VENV" && OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 bin/python -c '
import sys, lerobot, lerobot_anchors
assert "site-packages" in lerobot_anchors.__file__, lerobot_anchors.__file__
print("[setup] ok: lerobot", lerobot.__version__, "+ lerobot_anchors from", lerobot_anchors.__file__)
')
}

WANT_DEPS="$(hash_deps)"
WANT_SRC="$(hash_src)"
if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.deps-hash" 2>/dev/null)" = "$WANT_DEPS" ]; then
  if [ "$(cat "$VENV/.src-hash" 2>/dev/null)" = "$WANT_SRC" ]; then
    log "reusing $VENV (dependencies and sources unchanged)"
    exit 0
  fi
  log "sources changed: reinstalling the plugin wheel only"
  build_wheel
  PIP install -q --no-deps --force-reinstall "$WHEEL"
  smoke
  echo "$WANT_SRC" > "$VENV/.src-hash"
  exit 0
fi

PY="$(find_python)" || {
  echo "[setup] ERROR: no Python >= 3.12 with venv/ensurepip found (looked at \$PYTHON, PATH and pyenv)." >&2
  echo "[setup] Install one, e.g. 'sudo apt-get install python3.12 python3.12-venv' or 'pyenv install 3.12'," >&2
  echo "[setup] or point PYTHON=/path/to/python3.12 at it." >&2
  exit 1
}
t0=$SECONDS
log "building $VENV with $PY ($("$PY" --version))"
case "$VENV" in .venvs/*) ;; *) echo "[setup] refusing to rebuild $VENV (only .venvs/* is managed here)" >&2; exit 1 ;; esac
rm -rf "$VENV"
mkdir -p "$(dirname "$VENV")"
"$PY" -m venv "$VENV"
PIP install -q --upgrade pip

# 1. What a user has: stock LeRobot with the extras this plugin builds on.
log "step 1/3: stock lerobot[$LEROBOT_EXTRAS]==$LEROBOT_VERSION"
PIP install -q "lerobot[$LEROBOT_EXTRAS]==$LEROBOT_VERSION"
PIP freeze > "$VENV/freeze-stock.txt"
log "stock LeRobot installed ($(wc -l < "$VENV/freeze-stock.txt") packages, $((SECONDS - t0)) s)"

# 2. The plugin as a wheel: the dry run must not plan to change anything installed.
build_wheel
log "step 2/3: pip install --dry-run of the wheel with [all]"
PIP install -q --dry-run --report "$VENV/dry-run.json" "$WHEEL[all]" >/dev/null
"$VENV/bin/python" scripts/check_freeze.py dry-run "$VENV/freeze-stock.txt" "$VENV/dry-run.json"

# 3. The real install, non-editable, then before/after.
log "step 3/3: pip install of the wheel with [all]"
PIP install -q "$WHEEL[all]"
PIP freeze > "$VENV/freeze-plugin.txt"
"$VENV/bin/python" scripts/check_freeze.py compare "$VENV/freeze-stock.txt" "$VENV/freeze-plugin.txt"

# Test environment only (after the check, so it is not counted as the plugin's change): torchcodec needs
# FFmpeg's shared libraries; where they are missing it cannot load and LeRobot falls back to PyAV anyway.
if ! "$VENV/bin/python" -c 'from torchcodec.decoders import VideoDecoder' >/dev/null 2>&1; then
  log "torchcodec cannot load here (no FFmpeg libraries): uninstalling it so LeRobot uses PyAV quietly"
  PIP uninstall -y -q torchcodec >/dev/null 2>&1 || true
fi
smoke
echo "$WANT_SRC" > "$VENV/.src-hash"
echo "$WANT_DEPS" > "$VENV/.deps-hash"
log "done in $((SECONDS - t0)) s"
