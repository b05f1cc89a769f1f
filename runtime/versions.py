"""The versions of what matters on the car (`edge-run --version`, `edge-doctor`)."""

from __future__ import annotations

import platform
from importlib import metadata

PACKAGES = ("edge-drive", "numpy", "onnxruntime", "pyrealsense2", "pyvesc", "pyserial", "pillow", "evdev")


def versions() -> dict[str, str]:
    found = {"python": platform.python_version(), "kernel": platform.release()}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found
