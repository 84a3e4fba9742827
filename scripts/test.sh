#!/usr/bin/env bash
# The test command: sets up .venv if needed, then runs lint and the test suite (pytest args pass through).
# The suite runs in one pytest-xdist worker per core (CM2_TEST_WORKERS: a number, or 0 for one process), each
# test file in one worker (its module fixtures are built once), each worker on one thread unless
# OMP_NUM_THREADS says otherwise: two 2-thread processes on 2 cores slow each other many times over.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup_env.sh
.venv/bin/ruff check .
.venv/bin/ruff format --check .
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest -n "${CM2_TEST_WORKERS:-auto}" --dist loadfile "$@"
