#!/usr/bin/env bash
# Optional extra: installs habitat-sim into .venv from a local wheel folder (default ../shared/wheels) when it
# holds one. Idempotent (nothing happens when that version is already importable); --no-deps, so numpy and
# torch stay as they are (the wheel's metadata asks numpy>=2; numpy 1.26 works). No wheel: nothing to do.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
wheels="${HABITAT_SIM_WHEELS:-../shared/wheels}"
wheel="$(ls "$wheels"/habitat_sim-*.whl 2>/dev/null | sort | tail -1 || true)"
if [ -z "$wheel" ]; then
    echo "[habitat-sim] no wheel in $wheels: the embedded world only (habitat-sim tests skip)"
    exit 0
fi
version="$(basename "$wheel" | cut -d- -f2)"
have="$(.venv/bin/python -c 'import habitat_sim; print(habitat_sim.__version__)' 2>/dev/null | tail -1 || true)"
if [ "$have" = "$version" ]; then
    echo "[habitat-sim] $version already installed"
    exit 0
fi
echo "[habitat-sim] installing $(basename "$wheel") (--no-deps)"
.venv/bin/pip install -q --disable-pip-version-check --no-deps "$wheel"
.venv/bin/python -c 'import habitat_sim; print("[habitat-sim]", habitat_sim.__version__, "ready")' | tail -1
