# find_python: print the path of a Python >= 3.12 with venv and ensurepip (sourced by setup_env.sh and
# check_install.sh). Looks at $PYTHON, then PATH (3.12 first: the version everything is tested on), then
# pyenv's versions and the usual install folders; never a hard-coded interpreter. Returns 1 if none.
find_python() {
  local cands=() c
  [ -n "${PYTHON:-}" ] && cands+=("$PYTHON")
  cands+=(python3.12 python3.13 python3 python)
  if command -v pyenv >/dev/null 2>&1; then
    local root; root="$(pyenv root)"
    for c in "$root"/versions/3.1[2-9]*/bin/python3 "$root"/versions/3.[2-9][0-9]*/bin/python3; do
      [ -x "$c" ] && cands+=("$c")
    done
  fi
  for c in "$HOME"/.pyenv/versions/3.1[2-9]*/bin/python3 /usr/local/bin/python3.1[2-9] /usr/bin/python3.1[2-9]; do
    [ -x "$c" ] && cands+=("$c")
  done
  for c in "${cands[@]}"; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys, venv, ensurepip; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then
      command -v "$c"; return 0
    fi
  done
  return 1
}

# find_python_or_die TAG: find_python, or explain how to get one (prefixed with [TAG]) and exit 1.
find_python_or_die() {
  find_python && return 0
  echo "[$1] ERROR: no Python >= 3.12 with venv/ensurepip found (looked at \$PYTHON, PATH and pyenv)." >&2
  echo "[$1] Install one, e.g. 'sudo apt-get install python3.12 python3.12-venv' or 'pyenv install 3.12'," >&2
  echo "[$1] or point PYTHON=/path/to/python3.12 at it." >&2
  exit 1
}
