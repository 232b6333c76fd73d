#!/usr/bin/env bash
# Idempotent environment setup: Debian packages, .venv, torch (CPU pin) first, then the project.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
# open3d needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then need_apt+=(libusb-1.0-0); fi
# OpenCV headless and open3d need libgomp / libGL-free runtime pieces that stock images sometimes lack.
if ! ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1'; then need_apt+=(libgomp1); fi
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "[setup] installing Debian packages: ${need_apt[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv"
    "$PY" -m venv .venv
fi
VPY=.venv/bin/python
stamp=.venv/.thor2exp-installed
want="$(sha256sum pyproject.toml | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    echo "[setup] environment up to date"
    exit 0
fi
"$VPY" -m pip install -q --upgrade pip
# torch first, exactly pinned, so nothing later pulls a CUDA build.
"$VPY" -m pip install -q torch==2.13.0
"$VPY" -m pip install -q -e '.[dev,onnx]'
echo "$want" > "$stamp"
echo "[setup] done"
