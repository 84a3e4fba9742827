#!/usr/bin/env bash
# The main job on the embedded default world: sets up .venv if needed, then runs it (args pass through).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
exec .venv/bin/python -m cm2_habitat.main_job "$@"
