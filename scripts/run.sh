#!/usr/bin/env bash
# The project's main job, with its own set-up: bash scripts/run.sh [args of scripts/play_clips.py]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec "$VENV/bin/python" scripts/play_clips.py "$@"
