"""The versions of what matters on the car (`edge-run --version`, `edge-doctor`), and the CPU
class every speed figure is measured on (edge-bench names it)."""

from __future__ import annotations

import platform
from importlib import metadata
from pathlib import Path

PACKAGES = ("edge-drive", "numpy", "onnxruntime", "pyrealsense2", "pyvesc", "pyserial", "pillow", "evdev")


# The ISA features that decide what is fast here (integer matmuls above all: AVX2 alone, with
# VNNI, or on AMX's matrix units differ ~13x), in /proc/cpuinfo's names.
ISA_FEATURES = {
    "x86_64": ("avx2", "fma", "avx_vnni", "avx512f", "avx512_vnni", "avx512_bf16", "amx_int8", "amx_bf16"),
    "aarch64": ("asimd", "asimddp", "i8mm", "sve", "sve2", "bf16"),
}


def cpu() -> dict:
    """This machine's CPU: `model`, `machine` (x86_64, aarch64), `isa` (the ISA_FEATURES it
    has) and `cpu_class`, a short name for comparing figures ("x86-64 AVX2", "x86-64
    AVX2+AVX-VNNI", "x86-64 AVX-512+AMX", "aarch64 NEON+dotprod")."""
    machine = platform.machine()
    model, flags = platform.processor() or "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "Model") and model in ("", "unknown CPU", machine):
                model = value.strip()
            elif key in ("flags", "Features") and not flags:
                flags = set(value.split())
    except OSError:
        pass
    isa = [feature for feature in ISA_FEATURES.get(machine, ()) if feature in flags]
    return {"model": model, "machine": machine, "isa": isa, "cpu_class": _cpu_class(machine, set(isa))}


def _cpu_class(machine: str, isa: set[str]) -> str:
    if machine == "x86_64":
        names = [
            name
            for name, present in (
                ("AVX-512", "avx512f" in isa),
                ("AVX2", "avx2" in isa and "avx512f" not in isa),
                ("AVX-VNNI", "avx_vnni" in isa),
                ("VNNI", "avx512_vnni" in isa and "avx_vnni" not in isa),
                ("AMX", "amx_int8" in isa),
            )
            if present
        ]
        return "x86-64 " + ("+".join(names) or "SSE")
    if machine == "aarch64":
        extensions = (("dotprod", "asimddp"), ("i8mm", "i8mm"), ("SVE", "sve"))
        names = ["NEON"] + [name for name, flag in extensions if flag in isa]
        return "aarch64 " + "+".join(names)
    return machine


def versions() -> dict[str, str]:
    here = cpu()
    found = {
        "python": platform.python_version(),
        "kernel": platform.release(),
        "cpu": f"{here['model']} ({here['cpu_class']}: {' '.join(here['isa']) or 'no listed feature'})",
    }
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found
