#!/usr/bin/env bash
# Idempotent set-up on a fresh Debian machine with Python 3.11, as root or as a user with sudo: libosmesa6, xvfb +
# xdotool and chromium (apt, when missing), a .venv in the repo root with torch 2.13.0 (CPU) installed first, then
# this package with its dev and ray extras (the tests run Ray on loopback). Sourced by scripts/run.sh and
# scripts/test.sh; a rerun with nothing changed takes well under a second.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.setup-stamp"
PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3

# apt as root, or through sudo for a user; `env` carries DEBIAN_FRONTEND either way (a bare assignment after an
# empty $SUDO would be run as a command).
as_root() { if [ "$(id -u)" -eq 0 ]; then env DEBIAN_FRONTEND=noninteractive "$@"; else sudo env DEBIAN_FRONTEND=noninteractive "$@"; fi; }
APT_UPDATED=""
apt_install() {
  [ -n "$APT_UPDATED" ] || { as_root apt-get update -qq; APT_UPDATED=1; }
  as_root apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  echo "[setup] installing libosmesa6 (offscreen rendering)" >&2
  apt_install libosmesa6
fi
if ! command -v Xvfb >/dev/null 2>&1 || ! command -v xdotool >/dev/null 2>&1 \
    || ! ldconfig -p 2>/dev/null | grep -q libGLX_mesa; then
  echo "[setup] installing xvfb, xdotool and Mesa's GLX (the viewer test opens dm_control's viewer on a virtual display)" >&2
  apt_install xvfb xdotool libgl1-mesa-dri libglx-mesa0
fi
if ! command -v chromium >/dev/null 2>&1; then
  echo "[setup] installing chromium (headless browser: the report test plays its videos)" >&2
  apt_install chromium
fi

WANT="$(cat "$ROOT/pyproject.toml" "$ROOT/scripts/setup_env.sh" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  echo "[setup] creating/updating $VENV" >&2
  [ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # torch first and pinned: anything else would pull a multi-GB CUDA build.
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q -e "$ROOT[dev,ray]"
  echo "$WANT" > "$STAMP"
fi
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
