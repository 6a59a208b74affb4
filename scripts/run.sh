#!/usr/bin/env bash
# The project's main job, with its own set-up: the quick reproduction (demonstrations, every objective, Figure 3,
# videos, report) into runs/quick. Extra arguments go to svae-reproduce: bash scripts/run.sh --preset paper
# --out runs/paper (later options win).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec "$VENV/bin/python" -m svae_torchrl.reproduce --preset quick --out runs/quick "$@"
