"""edge-doctor against the librealsense software camera, the pseudo-terminal VESC and an exported
model, and with each of them missing or wrong."""

from __future__ import annotations

from pathlib import Path

import pyrealsense2 as rs
import pytest

from benchmarks.mock_devices import SoftwareCamera
from edge.preprocess import FrameSpec
from runtime import doctor
from runtime.config import load_config
from tests.support import RawVesc

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def marks(checks) -> dict[str, tuple[str, str]]:
    return {check.name: (check.mark, check.detail) for check in checks}


def test_a_ready_camera_vesc_and_model_pass(wire, exported_model):
    camera = SoftwareCamera(SPEC)
    camera.device.register_info(rs.camera_info.usb_type_descriptor, "3.2")
    camera.device.register_info(rs.camera_info.firmware_version, "5.16.0.1")
    checks = marks(doctor.check_camera(SPEC, 30, device=camera.device))
    assert {name: mark for name, (mark, _) in checks.items()} == {
        "camera": "✔", "camera firmware": "✔", "camera USB link": "✔", "camera streams": "✔",
    }  # fmt: skip
    model_checks, frame = doctor.check_model(str(exported_model))
    assert model_checks[0].mark == "✔" and (frame.raw_width, frame.raw_height) == (424, 240)
    vesc = marks(doctor.check_vesc(load_config(None, {"vesc.min_voltage": 9.9}), wire.port))
    assert vesc["VESC firmware"] == ("✔", "6.02 raw") and vesc["VESC timeout"][0] == "✔"
    assert vesc["VESC battery"] == ("✔", "12.0 V, no fault")
    assert not any(duty for _, duty in wire.of("duty"))  # the doctor only ever sends stops


def test_a_usb2_link_and_streams_the_camera_lacks_fail_with_what_to_do():
    camera = SoftwareCamera(SPEC)
    camera.device.register_info(rs.camera_info.usb_type_descriptor, "2.1")
    checks = marks(doctor.check_camera(FrameSpec(), 30, device=camera.device))  # 848x480: not offered
    assert checks["camera USB link"][0] == "✘" and "too slow for 848x480" in checks["camera USB link"][1]
    assert checks["camera streams"] == ("✘", "no RGB8 or Z16 at 848x480 @ 30 fps")


def test_a_missing_camera_port_or_model_fails(tmp_path):
    assert doctor.check_camera(SPEC, 30, serial="no-such-serial")[0].mark == "✘"
    port = doctor.check_vesc(load_config(), str(tmp_path / "ttyACM9"))
    assert port[0].mark == "✘" and "is not there" in port[0].detail
    model, frame = doctor.check_model(str(tmp_path / "none.onnx"))
    assert model[0].mark == "✘" and frame is None


@pytest.mark.parametrize(
    ("trouble", "name", "detail"),
    [("silent", "VESC", "does not answer COMM_FW_VERSION"), ("long timeout", "VESC timeout", "1000 ms"),
     ("busy", "VESC port exclusive", "is held by another program")],
)  # fmt: skip
def test_a_vesc_that_is_silent_slow_to_time_out_or_busy_fails(trouble, name, detail):
    from runtime.config import SpeedSettings, SteeringSettings
    from runtime.vesc import Vesc

    with RawVesc(answer=trouble != "silent") as wire:
        wire.timeout_ms = 1000 if trouble == "long timeout" else 250
        holder = Vesc(wire.port, SteeringSettings(), SpeedSettings())
        if trouble == "busy":
            holder.__enter__()
        try:
            checks = marks(doctor.check_vesc(load_config(), wire.port))
        finally:
            if trouble == "busy":
                holder.__exit__(None, None, None)
    assert checks[name][0] == "✘" and detail in checks[name][1]


def test_the_exit_code_is_0_only_when_every_check_passes(monkeypatch, capsys, exported_model, wire):
    good = [doctor.Check("✔", "a", "fine"), doctor.Check("·", "b", "told")]
    monkeypatch.setattr(doctor, "examine", lambda *args, **kwargs: good)
    assert doctor.main(["--model", str(exported_model)]) == 0
    monkeypatch.setattr(
        doctor, "examine", lambda *args, **kwargs: [*good, doctor.Check("✘", "c", "bad", "fix it")]
    )
    assert doctor.main(["--model", str(exported_model)]) == 1
    out = capsys.readouterr().out
    assert "✘ c: bad — fix it" in out and "not ready: 1 of 3 checks failed" in out


def test_another_distributions_package_of_one_of_our_names_fails():
    assert doctor.check_packages()[0].mark == "✔"  # this environment: ours only
    ours = {name: ["edge-drive"] for name in ("edge", "runtime", "export", "benchmarks")}
    (check,) = doctor.check_packages({**ours, "runtime": ["edge-drive", "other-runtime"]})
    assert check.mark == "✘" and check.detail == "runtime also from other-runtime"
    assert "virtual environment of its own" in check.remedy


def test_the_shipped_udev_rule_names_no_vesc_until_its_serial_is_filled_in(tmp_path, monkeypatch):
    """0483:5740 is every STM32 board's: a generic rule would name whichever one enumerated."""
    shipped = Path("runtime/deploy/99-edge-car.rules").read_text()
    vesc_rules = [line for line in shipped.splitlines() if 'SYMLINK+="sensors/vesc"' in line]
    assert vesc_rules and all('ATTRS{serial}=="' in line for line in vesc_rules)
    installed = tmp_path / "99-edge-car.rules"
    monkeypatch.setattr(doctor, "RULES", installed)
    installed.write_text(shipped)
    rule = next(check for check in doctor.check_computer(str(tmp_path)) if check.name == "udev rule")
    assert rule.mark == "✘" and "YOUR-VESC-SERIAL" in rule.detail
    installed.write_text(shipped.replace("YOUR-VESC-SERIAL", "3A0033001247"))
    rule = next(check for check in doctor.check_computer(str(tmp_path)) if check.name == "udev rule")
    assert rule.mark == "✔"


def test_the_unit_reads_input_devices_only_with_the_gamepad_drop_in():
    unit = Path("runtime/deploy/edge-run.service").read_text()
    assert "input" not in unit.split("SupplementaryGroups=")[1].splitlines()[0] and "char-input" not in unit
    drop_in = Path("runtime/deploy/gamepad.conf").read_text()
    assert "SupplementaryGroups=input" in drop_in and "DeviceAllow=char-input r" in drop_in
