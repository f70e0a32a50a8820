#!/usr/bin/env bash
# One-command set-up for a fresh Debian/Ubuntu machine with Python 3.11+.
# Installs the system libraries for headless OpenGL (EGL + Mesa's software
# rasteriser), creates .venv and installs the project with its dev extra.
# Safe to run again: every step is idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

need_pkgs=()
for p in libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgbm1; do
    dpkg -s "$p" >/dev/null 2>&1 || need_pkgs+=("$p")
done
if [ ${#need_pkgs[@]} -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "installing system packages: ${need_pkgs[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_pkgs[@]}"
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[dev]"
.venv/bin/python -c "import tpods_vision, cv2, moderngl; print('tpods-vision set up in .venv')"
