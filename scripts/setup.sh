#!/usr/bin/env bash
# Creates or updates the virtual environment with everything this project needs:
# the system's libusb (pyrealsense2 loads it), the CPU build of torch, the project and extras,
# for the simulator EGL and Mesa (its GL camera), and for development Debian's chromium (the
# dashboard's browser test).
# Usage: scripts/setup.sh [extras]   (default: train,sim,sweep,teleop,dev; the car: "car" or "teleop")
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${VENV:-.venv}
extras=${1:-train,sim,sweep,teleop,dev}

apt_install() {  # Debian packages, as root or with sudo
    echo "setup: installing the Debian packages $* "
    if [ "$(id -u)" = 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@"
    elif command -v sudo >/dev/null; then
        sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@"
    else
        echo "setup: cannot install $* without root; run: apt-get install $*" >&2
        exit 1
    fi
}

needed=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || needed+=(libusb-1.0-0)  # pyrealsense2 loads it
if [[ ",$extras," == *",dev,"* ]] && ! command -v chromium >/dev/null; then
    needed+=(chromium)  # a real browser for the dashboard's test
fi
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q 'ok installed'; }
if [[ ",$extras," == *",sim,"* ]]; then  # the simulator's GL camera: EGL and Mesa's software rasterizer
    for package in libegl1 libgl1-mesa-dri; do
        installed "$package" || needed+=("$package")
    done
fi
[ ${#needed[@]} -eq 0 ] || apt_install "${needed[@]}"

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
