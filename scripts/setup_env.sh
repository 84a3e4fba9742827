#!/usr/bin/env bash
# Creates or updates the project's virtual environment (.venv) idempotently on a fresh machine.
# torch 2.14.1 / torchvision 0.29.1 come from the machine's local wheel disk; nothing pulls another torch.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

# Headless OpenGL (Mesa llvmpipe through EGL) for the embedded world's renderer.
# ldconfig lives in /sbin, which a minimal PATH (env -i, cron) leaves out.
ldconfig_bin="$(command -v ldconfig || echo /sbin/ldconfig)"
if ! "$ldconfig_bin" -p 2>/dev/null | grep -q "libEGL_mesa.so"; then
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
        echo "[setup] installing Mesa EGL (libegl1 libegl-mesa0 libgl1-mesa-dri)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
    else
        echo "[setup] WARNING: Mesa EGL is missing; install libegl1 libegl-mesa0 libgl1-mesa-dri" >&2
    fi
fi

PYTHON_BIN="${PYTHON:-python3.11}"
command -v "$PYTHON_BIN" >/dev/null || PYTHON_BIN=python3
"$PYTHON_BIN" -c 'import sys; assert sys.version_info[:2] == (3, 11), f"Python 3.11 needed, got {sys.version}"'
[ -x .venv/bin/python ] || "$PYTHON_BIN" -m venv .venv

stamp=.venv/.cm2_habitat_installed
want="$(cat pyproject.toml setup.py scripts/setup_env.sh | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] || ! .venv/bin/python -c "import cm2_habitat, habitat, torch" 2>/dev/null; then
    echo "[setup] installing into .venv (torch from the local disk, then cm2-habitat editable)"
    .venv/bin/pip install -q --disable-pip-version-check torch==2.14.1 torchvision==0.29.1
    .venv/bin/pip install -q --disable-pip-version-check -e ".[dev]"
    echo "$want" >"$stamp"
fi
echo "[setup] .venv ready: $(.venv/bin/python -c 'import torch, habitat; print("torch", torch.__version__, "habitat-lab", habitat.__version__)' 2>/dev/null | tail -1)"
