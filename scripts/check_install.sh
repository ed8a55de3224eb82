#!/usr/bin/env bash
# The freeze check on the LeRobot setups people have: for each stock recipe and LeRobot release, a fresh venv
# with the stock recipe only, then the plugin wheel with the extras that recipe's user adds; FAILS when any
# package the stock recipe installed changed version or disappeared, or when `lerobot-train --help` does not
# list --continual.sampler. Prints a table (recipe, release, packages before, packages changed).
#
#   scripts/check_install.sh                                   every recipe x every supported release
#   scripts/check_install.sh --recipe=smolvla --lerobot=0.7.1  one cell (what .ci/run calls)
#   scripts/check_install.sh --recipe=bare,pi --lerobot=0.6.1,0.7.1 --wheel=dist/lerobot_policy_anchors-0.1.0-py3-none-any.whl
#   scripts/check_install.sh --list                            the recipes
#
# Options: --recipe=NAME[,NAME...] (default: all), --lerobot=VERSION[,VERSION...] (default: every supported
# release), --wheel=PATH (default: built once from this checkout), --keep (keep each venv; default: removed
# after its check, a venv with CUDA torch is ~5-6 GB), --table=FILE (also write the table there).
#
# The only allowed change: one that the LeRobot extras `lerobot-train` itself needs (TRAIN_EXTRAS) make on
# their own. A bare `pip install lerobot` cannot run `lerobot-train` (it needs `datasets` and `accelerate`),
# so the plugin's core requires `lerobot[dataset,training]`; the script measures `pip install --dry-run
# --report "lerobot[dataset,training]==VERSION"` in the same stock venv, and a change that this plans by
# itself (same package, same version) is listed in the table's "allowed" column instead of failing.
#
# Venvs live under .venvs/check-<recipe>-<release>/ (ignored by git). One cell at a time: pip shares its cache
# and each venv is several GB.
set -euo pipefail
CALLER_PWD="$PWD"
cd "$(dirname "$0")/.."
# shellcheck source=lerobot_versions.sh
source scripts/lerobot_versions.sh
# shellcheck source=find_python.sh
source scripts/find_python.sh

# The LeRobot extras `lerobot-train` needs on every supported release (lerobot.datasets requires `datasets`
# and `av` (extra `dataset`), lerobot_train.py requires `accelerate` (extra `training`), which also brings the
# release's tracker: wandb on 0.6.1, trackio on 0.7).
TRAIN_EXTRAS="dataset,training"

# name | LeRobot extras of the stock install | the plugin's extras that recipe's user adds | who
RECIPES=(
  "bare||-|pip install lerobot, then the plain plugin"
  "bare-fetch||fetch|pip install lerobot, then the plugin for the fetch_goals suite"
  "smolvla|smolvla|fetch,language|a SmolVLA user: simulated suite + language conditioning"
  "pi|pi|fetch,language|a pi0 / pi0.5 user: simulated suite + language conditioning"
  "diffusion|dataset,training,diffusion|diffusion,fetch|a diffusion-policy user (this repository's test recipe)"
)

usage() {
  sed -n '2,23p' scripts/check_install.sh | sed 's/^# \{0,1\}//'
}

recipe_field() {  # NAME FIELD(1-4): print the field of recipe NAME; fails for an unknown name
  local r
  for r in "${RECIPES[@]}"; do
    if [ "${r%%|*}" = "$1" ]; then
      echo "$r" | cut -d'|' -f"$2"
      return 0
    fi
  done
  return 1
}

recipes=() versions=() WHEEL="" KEEP=0 TABLE_FILE=""
for a in "$@"; do
  case "$a" in
    --recipe=*) IFS=, read -r -a recipes <<< "${a#--recipe=}" ;;
    --lerobot=*) IFS=, read -r -a versions <<< "${a#--lerobot=}" ;;
    --wheel=*) WHEEL="${a#--wheel=}"; case "$WHEEL" in /*) ;; *) WHEEL="$CALLER_PWD/$WHEEL" ;; esac ;;
    --keep) KEEP=1 ;;
    --table=*) TABLE_FILE="${a#--table=}"; case "$TABLE_FILE" in /*) ;; *) TABLE_FILE="$CALLER_PWD/$TABLE_FILE" ;; esac ;;
    --list)
      printf '%-12s %-28s %-18s %s\n' recipe "stock install" "plugin extras" who
      for r in "${RECIPES[@]}"; do
        IFS='|' read -r n lx px who <<< "$r"
        printf '%-12s %-28s %-18s %s\n' "$n" "lerobot${lx:+[$lx]}" "${px/#-/(none)}" "$who"
      done
      exit 0 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "[check_install] unknown argument $a (see --help)" >&2; exit 2 ;;
  esac
done
[ ${#recipes[@]} -gt 0 ] || for r in "${RECIPES[@]}"; do recipes+=("${r%%|*}"); done
[ ${#versions[@]} -gt 0 ] || versions=("${SUPPORTED_LEROBOT_VERSIONS[@]}")
for n in "${recipes[@]}"; do
  recipe_field "$n" 1 >/dev/null || {
    echo "[check_install] --recipe=$n is not a known recipe; known: $(for r in "${RECIPES[@]}"; do printf '%s ' "${r%%|*}"; done)" >&2
    exit 2
  }
done
if [ -n "$WHEEL" ] && [ ! -f "$WHEEL" ]; then
  echo "[check_install] --wheel=$WHEEL does not exist" >&2
  exit 2
fi

PY="$(find_python_or_die check_install)"
log() { echo "[check_install $CELL] $*"; }
# (The grep drops a warning that some machines' pip configuration prints once per package.)
PIP() { "$VENV/bin/python" -m pip "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2); }

WORK="$(mktemp -d)"
cleanup() {
  rm -rf "$WORK"
  if [ "$KEEP" = 0 ] && [ -n "${VENV:-}" ]; then rm -rf "$VENV"; fi
}
trap cleanup EXIT

build_wheel() {  # once, with the first fresh venv's pip (one build at a time in the source tree)
  [ -n "$WHEEL" ] && return 0
  mkdir -p "$WORK/wheel" .venvs
  log "building the plugin wheel"
  if command -v flock >/dev/null 2>&1; then
    flock .venvs/.wheel-build.lock "$VENV/bin/python" -m pip wheel -q --no-deps -w "$WORK/wheel" . >/dev/null \
      2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
  else
    PIP wheel -q --no-deps -w "$WORK/wheel" . >/dev/null
  fi
  WHEEL="$(ls "$WORK"/wheel/lerobot_policy_anchors-*.whl)"
}

rows=()
status=0
must() {  # CMD...: run it; on failure say which step failed (set -e does not apply inside `f || ...`)
  "$@" || { log "ERROR: '$*' failed (exit $?)"; return 1; }
}
check_one() {  # RECIPE VERSION: one cell; sets ROW; returns 1 when the cell failed
  local name="$1" version="$2" lx px spec t0=$SECONDS result="ok" help_ok="no" counts
  lx="$(recipe_field "$name" 2)"
  px="$(recipe_field "$name" 3)"
  [ "$px" = "-" ] && px=""
  CELL="$name@$version"
  VENV=".venvs/check-$name-$version"
  ROW="$name|lerobot${lx:+[$lx]}|$version|${px:+[$px]}|?|?|?|?|?|ERROR|0"
  rm -rf "$VENV"
  log "fresh venv $VENV with $PY ($("$PY" --version 2>&1))"
  must "$PY" -m venv "$VENV" || return 1
  must PIP install -q --upgrade pip || return 1
  spec="lerobot${lx:+[$lx]}==$version"
  log "stock: pip install \"$spec\""
  must PIP install -q "$spec" || return 1
  PIP freeze > "$WORK/before.txt" || return 1
  # What the LeRobot extras lerobot-train needs would change on their own (allowed, shown apart).
  must PIP install -q --dry-run --report "$WORK/train-extras.json" "lerobot[$TRAIN_EXTRAS]==$version" >/dev/null || return 1
  must build_wheel || return 1
  log "plugin: pip install \"$(basename "$WHEEL")${px:+[$px]}\""
  must PIP install -q "$WHEEL${px:+[$px]}" || return 1
  PIP freeze > "$WORK/after.txt" || return 1
  "$VENV/bin/python" scripts/check_freeze.py compare "$WORK/before.txt" "$WORK/after.txt" \
    --allowed "$WORK/train-extras.json" --summary "$WORK/summary.json" || result="FAILED"
  [ -f "$WORK/summary.json" ] || return 1
  # Outside the repository, so only the installed wheel can answer.
  if (cd "$VENV" && OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 WANDB_MODE=disabled bin/lerobot-train --help 2>/dev/null) \
      | grep -q -- "--continual.sampler"; then
    help_ok="yes"
  else
    result="FAILED"
    log "lerobot-train --help does not list --continual.sampler"
  fi
  counts="$("$VENV/bin/python" - "$WORK/summary.json" <<'PYEOF'
import json, sys
s = json.load(open(sys.argv[1]))
short = lambda items: "; ".join(i.split(": ", 1)[-1] for i in items) or "0"
print(f"{s['before']}|{len(s['added'])}|{short(s['changed'])}|{short(s['allowed'])}")
PYEOF
)" || return 1
  rm -f "$WORK/summary.json"
  ROW="$name|lerobot${lx:+[$lx]}|$version|${px:+[$px]}|$counts|$help_ok|$result|$((SECONDS - t0))"
  log "$result in $((SECONDS - t0)) s"
  [ "$result" = ok ]
}

for v in "${versions[@]}"; do
  for n in "${recipes[@]}"; do
    ROW=""
    check_one "$n" "$v" || status=1
    rows+=("$ROW")
    if [ "$KEEP" = 0 ]; then rm -rf "$VENV"; fi
  done
done

table() {
  echo "| recipe | stock install | release | plugin extras | packages before | added | changed | allowed (lerobot[$TRAIN_EXTRAS] alone) | \`--continual.sampler\` | result | s |"
  echo "|---|---|---|---|---|---|---|---|---|---|---|"
  local r
  for r in "${rows[@]}"; do
    IFS='|' read -r n lx v px before added changed allowed help result secs <<< "$r"
    echo "| $n | \`$lx\` | $v | ${px:-(none)} | $before | $added | $changed | $allowed | $help | $result | $secs |"
  done
}
echo
table
[ -n "$TABLE_FILE" ] && table > "$TABLE_FILE"
exit $status
