#!/usr/bin/env bash
# Set relnav up on this machine (system library, virtual environment with pinned versions), then
# run one of:   run   - the main job          test - the test suite (extra args go to pytest)
# Safe to run again: set-up is skipped when nothing changed (stamp: hash of the lock file).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
what=${1:-run}; shift || true

say() { printf 'relnav setup: %s\n' "$*" >&2; }

# --- system packages --------------------------------------------------------------------------
need_pkgs=()
libs=$(ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null || true)   # (not piped: grep -q + pipefail = SIGPIPE)
grep -q 'libusb-1.0.so.0' <<<"$libs" || need_pkgs+=(libusb-1.0-0)   # open3d needs it at import
if [ "$what" = test ] && ! command -v chromium >/dev/null 2>&1; then
  need_pkgs+=(chromium)   # headless browser for the viewer tests
fi
if [ "$what" = test ] && ! command -v openssl >/dev/null 2>&1; then
  need_pkgs+=(openssl)    # makes the throw-away certificates of the TLS transport test
fi
if [ ${#need_pkgs[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing system packages: ${need_pkgs[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null && apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}" >/dev/null \
      || { say "apt-get could not install ${need_pkgs[*]}; install them by hand (Debian: apt-get install ${need_pkgs[*]})"; exit 1; }
  elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
    say "installing system packages with sudo: ${need_pkgs[*]}"
    sudo apt-get update -qq >/dev/null && sudo apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}" >/dev/null
  else
    say "missing system packages: ${need_pkgs[*]}; not root, so cannot install them."
    say "ask an administrator for: apt-get install ${need_pkgs[*]}"
    exit 1
  fi
fi

# --- Python and the virtual environment --------------------------------------------------------
PY=""
for c in python3.11 python3.12 python3; do
  if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(not ((3,11) <= sys.version_info[:2] < (3,13)))'; then
    PY=$c; break
  fi
done
[ -n "$PY" ] || { say "need Python 3.11 or 3.12 (found: $(python3 --version 2>&1))"; exit 1; }

VENV=${RELNAV_VENV:-$ROOT/.venv}
LOCK=$ROOT/tools/requirements.lock
stamp_want=$( (cat "$LOCK" pyproject.toml; "$PY" --version) | sha256sum | cut -c1-16)
stamp_file=$VENV/.relnav-setup-stamp
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$stamp_file" 2>/dev/null)" != "$stamp_want" ]; then
  say "creating the virtual environment in $VENV (first time: about 1-2 minutes)"
  log=$VENV.setup.log
  : > "$log"
  pipi() { "$VENV/bin/python" -m pip install --disable-pip-version-check "$@" >>"$log" 2>&1 \
             || { tail -n 30 "$log" >&2; say "pip install $* failed (whole log: $log)"; exit 1; }; }
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  pipi -r "$LOCK"
  pipi --no-deps -e "$ROOT"
  "$VENV/bin/python" -c 'import open3d, gtsam, cv2, viser, zenoh, msgspec, rosbags' \
    || { say "the virtual environment is incomplete (see the errors above)"; exit 1; }
  echo "$stamp_want" > "$stamp_file"
fi
export PATH="$VENV/bin:$PATH"
export MPLBACKEND=Agg

case "$what" in
  run)
    exec "$VENV/bin/python" -m tools.main_job "$@" ;;
  test)
    exec "$VENV/bin/python" -m pytest "$@" ;;
  *)
    say "unknown action '$what' (use: run | test)"; exit 2 ;;
esac
