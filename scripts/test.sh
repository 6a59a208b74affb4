#!/usr/bin/env bash
# The test suite, with its own set-up: bash scripts/test.sh [pytest args]
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec "$VENV/bin/python" -m pytest "$@"
