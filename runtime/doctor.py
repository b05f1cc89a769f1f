"""`edge-doctor`: is this car ready? One line a check, ✔ or ✘ and what to do; exit code 0 only
when nothing failed (· lines inform and fail nothing).

    edge-doctor [--config /etc/edge/car.toml] [--model model.onnx] [--port /dev/sensors/vesc]

The camera (found, firmware, a USB 3 link, the model's streams), the VESC (port, exclusive,
firmware, communication timeout, battery), the model (verified without torch, fits the camera),
the computer (CPU governor and frequency, free cores, disk speed for recording), the
deployment files (systemd unit, udev rule) and the installed packages (no other distribution's
`runtime`, `edge`, `export` or `benchmarks` beside ours). The VESC gets stops only: nothing moves.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from edge.preprocess import FrameSpec
from runtime.config import RunConfig, load_config
from runtime.errors import RuntimeFault
from runtime.versions import versions
from runtime.vesc_reader import SAFE_TIMEOUT_MS

OK, FAIL, INFO = "✔", "✘", "·"
RECORD_MB_S = 60  # 848×480 RGB-D at 30 fps, uncompressed
UNIT = Path("/etc/systemd/system/edge-run.service")
RULES = Path("/etc/udev/rules.d/99-edge-car.rules")
PLACEHOLDER = "YOUR-VESC-SERIAL"  # in the shipped rule, until a person puts the VESC's serial there


@dataclass(frozen=True)
class Check:
    mark: str
    name: str
    detail: str
    remedy: str = ""

    def __str__(self) -> str:
        return f"{self.mark} {self.name}: {self.detail}" + (f" — {self.remedy}" if self.remedy else "")


def check_camera(frame: FrameSpec, fps: int, serial: str = "", device=None) -> list[Check]:
    import pyrealsense2 as rs

    if device is None:
        devices = list(rs.context().query_devices())
        if serial:
            devices = [d for d in devices if _info(d, rs.camera_info.serial_number) == serial]
        if not devices:
            which = f" with serial {serial}" if serial else ""
            remedy = "a USB 3 cable and port, the udev rule (runtime/deploy/); rs-enumerate-devices"
            return [Check(FAIL, "camera", f"no RealSense camera found{which}", remedy)]
        device = devices[0]
    name, number = _info(device, rs.camera_info.name) or "camera", _info(device, rs.camera_info.serial_number)
    checks = [Check(OK, "camera", f"{name}" + (f" (serial {number})" if number else ""))]
    firmware = _info(device, rs.camera_info.firmware_version)
    recommended = _info(device, rs.camera_info.recommended_firmware_version)
    if not firmware:
        checks.append(Check(INFO, "camera firmware", "not told"))
    elif recommended and _version(firmware) < _version(recommended):
        update = "update it (rs-fw-update or realsense-viewer)"
        checks.append(Check(FAIL, "camera firmware", f"{firmware}, older than {recommended}", update))
    else:
        checks.append(Check(OK, "camera firmware", firmware))
    usb = _info(device, rs.camera_info.usb_type_descriptor)
    if not usb:
        checks.append(Check(INFO, "camera USB link", "not told"))
    elif usb.startswith("2"):
        slow = f"USB {usb}: too slow for {frame.raw_width}x{frame.raw_height} RGB-D at {fps} fps"
        checks.append(Check(FAIL, "camera USB link", slow, "a USB 3 port (blue) and a USB 3 cable, no hub"))
    else:
        checks.append(Check(OK, "camera USB link", f"USB {usb}"))
    found = set()
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            video = profile.as_video_stream_profile()
            if (video.width(), video.height(), profile.fps()) == (frame.raw_width, frame.raw_height, fps):
                found.add((profile.stream_type(), profile.format()))
    wanted = {"RGB8": (rs.stream.color, rs.format.rgb8), "Z16": (rs.stream.depth, rs.format.z16)}
    missing = [label for label, stream in wanted.items() if stream not in found]
    streams = f"{frame.raw_width}x{frame.raw_height} @ {fps} fps"
    if missing:
        remedy = "a resolution and rate the camera offers, or a model exported for them"
        checks.append(Check(FAIL, "camera streams", f"no {' or '.join(missing)} at {streams}", remedy))
    else:
        checks.append(Check(OK, "camera streams", f"RGB8 and Z16 at {streams} (the model's)"))
    return checks


def check_vesc(config: RunConfig, port: str) -> list[Check]:
    from runtime.errors import ActuatorError
    from runtime.vesc import Vesc

    if not os.path.exists(port):
        return [
            Check(FAIL, "VESC port", f"{port} is not there", "the cable, the udev rule (/dev/sensors/vesc)")
        ]
    checks = [Check(OK, "VESC port", port)]
    vesc = Vesc(port, config.steering, config.speed, config.vesc.baud, min_voltage=config.vesc.min_voltage)
    reports = vesc.reports
    try:
        with vesc:
            checks.append(Check(OK, "VESC port exclusive", "no other program holds it"))
            vesc.request_values()
            deadline = time.monotonic() + 1.0
            while None in (reports.firmware, reports.app_timeout, reports.values):
                if time.monotonic() > deadline:
                    break
                time.sleep(0.02)
    except ActuatorError as error:
        return checks + [Check(FAIL, "VESC port exclusive", str(error))]
    firmware, timeout, values = reports.firmware, reports.app_timeout, reports.values
    if firmware is None:
        return checks + [
            Check(
                FAIL, "VESC", "does not answer COMM_FW_VERSION", "the baud rate, the cable, the VESC's power"
            )
        ]
    checks.append(Check(OK, "VESC firmware", f"{firmware.version} {firmware.hardware}".strip()))
    advice = f"VESC Tool: App Settings → General → Timeout ≤ {SAFE_TIMEOUT_MS} ms, a brake current"
    if timeout is None:
        checks.append(Check(FAIL, "VESC timeout", "not told (firmware older than 3.50?)", advice))
    elif not 0 < timeout.timeout_ms <= SAFE_TIMEOUT_MS:
        checks.append(Check(FAIL, "VESC timeout", f"{timeout.timeout_ms} ms", advice))
    else:
        checks.append(
            Check(OK, "VESC timeout", f"{timeout.timeout_ms} ms, brake {timeout.brake_current_a:g} A")
        )
    if values is None:
        checks.append(Check(FAIL, "VESC values", "no answer to COMM_GET_VALUES", "the VESC's firmware"))
    elif reports.fault():
        checks.append(
            Check(FAIL, "VESC values", reports.fault(), "charge or replace the battery; VESC Tool's faults")
        )
    else:
        checks.append(Check(OK, "VESC battery", f"{values.voltage_in_v:.1f} V, no fault"))
    return checks


def check_model(path: str) -> tuple[list[Check], FrameSpec | None]:
    from edge.verify import VerifyError, verify_model

    if not path:
        return [
            Check(FAIL, "model", "model.path is empty", "--model model.onnx or model.path in car.toml")
        ], None
    try:
        report = verify_model(path)
    except VerifyError as error:
        return [Check(FAIL, "model", str(error), "re-export it with edge-export")], None
    meta = report.metadata
    frame = meta.frame
    detail = f"{meta.architecture} ({Path(path).name}): verified; takes {frame.raw_width}x{frame.raw_height}"
    return [Check(OK, "model", detail)], frame


def check_computer(record_dir: str, loop_cores: int = 2) -> list[Check]:
    checks = []
    governor = Path("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor")
    if governor.is_file():
        name = governor.read_text().strip()
        mark = OK if name == "performance" else FAIL
        checks.append(
            Check(
                mark, "CPU governor", name, "" if mark == OK else "sudo cpupower frequency-set -g performance"
            )
        )
        current, top = (
            governor.with_name(f).read_text().strip() for f in ("scaling_cur_freq", "cpuinfo_max_freq")
        )
        checks.append(Check(INFO, "CPU frequency", f"{int(current) / 1e6:.2f} of {int(top) / 1e6:.2f} GHz"))
    else:
        checks.append(Check(INFO, "CPU governor", "not exposed (a virtual machine?)"))
    cores, load = os.cpu_count() or 1, os.getloadavg()[0]
    free = cores - load
    mark = OK if free >= loop_cores - 0.5 else FAIL  # the loop's two threads, and the camera's
    remedy = "" if mark == OK else "other programs take the cores the loop and the camera need"
    checks.append(Check(mark, "free cores", f"{free:.1f} of {cores} (load {load:.2f})", remedy))
    checks.append(_disk_speed(Path(record_dir or tempfile.gettempdir())))
    for path, what in ((UNIT, "systemd unit"), (RULES, "udev rule")):
        if not path.is_file():
            install = f"sudo cp runtime/deploy/{path.name} {path.parent}/"
            checks.append(Check(FAIL, what, f"{path} is not installed", install))
        elif path == RULES and PLACEHOLDER in path.read_text():
            remedy = "put your VESC's serial there (udevadm info -a /dev/ttyACM0 | grep serial)"
            checks.append(Check(FAIL, what, f"{path} still says {PLACEHOLDER}: no VESC is named", remedy))
        else:
            checks.append(Check(OK, what, str(path)))
    return checks


def check_packages(owners: dict[str, list[str]] | None = None) -> list[Check]:
    """Our four top-level names are generic (docs/architecture.md): another distribution that
    installs one of them into the same environment shadows ours or is shadowed by it."""
    import importlib.metadata

    owners = importlib.metadata.packages_distributions() if owners is None else owners
    ours = ("edge", "runtime", "export", "benchmarks")
    clashes = {name: others for name in ours if (others := sorted({*owners.get(name, [])} - {"edge-drive"}))}
    if not clashes:
        return [Check(OK, "installed packages", "edge, runtime, export, benchmarks: edge-drive's only")]
    detail = "; ".join(f"{name} also from {', '.join(others)}" for name, others in clashes.items())
    remedy = "install edge-drive into a virtual environment of its own (scripts/setup.sh car)"
    return [Check(FAIL, "installed packages", detail, remedy)]


def _disk_speed(directory: Path, megabytes: int = 64) -> Check:
    """Writes and syncs `megabytes` MB where recordings go."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        block = os.urandom(1 << 20)
        with tempfile.NamedTemporaryFile(dir=directory) as file:
            started = time.monotonic()
            for _ in range(megabytes):
                file.write(block)
            file.flush()
            os.fsync(file.fileno())
            speed = megabytes / (time.monotonic() - started)
    except OSError as error:
        return Check(
            FAIL, "recording disk", f"{directory}: {error.strerror}", "output.record: a writable directory"
        )
    mark = OK if speed >= RECORD_MB_S else FAIL
    remedy = (
        "" if mark == OK else f"recording 848×480 RGB-D at 30 fps needs ~{RECORD_MB_S} MB/s: a faster disk"
    )
    return Check(mark, "recording disk", f"{directory}: {speed:.0f} MB/s", remedy)


def _info(device, field) -> str:
    return device.get_info(field) if device.supports(field) else ""


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split(".") if part.isdigit())


def examine(config: RunConfig, port: str, camera_device=None) -> list[Check]:
    checks = [Check(INFO, "versions", ", ".join(f"{name} {version}" for name, version in versions().items()))]
    model_checks, frame = check_model(config.model.path)
    checks += model_checks
    checks += check_camera(frame or FrameSpec(), config.camera.fps, config.camera.serial, camera_device)
    checks += check_vesc(config, port)
    checks += check_computer(config.output.record)
    checks += check_packages()
    return checks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="edge-doctor", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="car.toml (default: the defaults)")
    parser.add_argument("--model", help="the model (overrides model.path)")
    parser.add_argument("--port", help="the VESC's port (overrides vesc.port)")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config, {"model.path": args.model, "vesc.port": args.port})
    except RuntimeFault as error:
        print(f"edge-doctor: error: {error}", file=sys.stderr)
        return error.exit_code
    checks = examine(config, config.vesc.port)
    for check in checks:
        print(check, flush=True)
    failed = [check for check in checks if check.mark == FAIL]
    print(f"\n{'not ready' if failed else 'ready'}: {len(failed)} of {len(checks)} checks failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
