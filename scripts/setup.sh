#!/usr/bin/env bash
# Creates or updates the virtual environment with everything this project needs:
# the system's libusb (pyrealsense2 loads it), the CPU build of torch, the project and extras.
# Usage: scripts/setup.sh [extras]   (default: train,sim,sweep,teleop,dev; the car: "car" or "teleop")
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${VENV:-.venv}
extras=${1:-train,sim,sweep,teleop,dev}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "setup: installing the Debian package libusb-1.0-0 (needed by pyrealsense2)"
    if [ "$(id -u)" = 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
    elif command -v sudo >/dev/null; then
        sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
    else
        echo "setup: cannot install libusb-1.0-0 without root; run: apt-get install libusb-1.0-0" >&2
        exit 1
    fi
fi

[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
stamp="$venv/.installed-$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)-${extras//,/+}"
if [ ! -f "$stamp" ]; then
    if [[ ",$extras," == *",train,"* ]] && ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
        # A bare 'torch' requirement would pull a multi-GB CUDA build; take the CPU build first.
        "$venv/bin/pip" install -q "torch==2.13.0"
    fi
    if [ "$extras" = car ]; then
        "$venv/bin/pip" install -q -e .
    else
        "$venv/bin/pip" install -q -e ".[$extras]"
    fi
    rm -f "$venv"/.installed-*
    touch "$stamp"
fi
