"""edge-calibrate driven through a pseudo-terminal (pexpect), a person's keys in, car.toml out;
the motor moves only while the space bar is held in the speed step."""

from __future__ import annotations

import math
import re
import shutil
import sys
import time

import pytest

from runtime.config import load_config

pexpect = pytest.importorskip("pexpect")

LEFT, RIGHT = "\x1b[D", "\x1b[C"


def start(tmp_path, wire):
    config = tmp_path / "car.toml"
    shutil.copy("runtime/deploy/car.toml", config)
    command = ["-m", "runtime.calibrate", "--config", str(config), "--port", wire.port, "--duty", "0.05"]
    child = pexpect.spawn(sys.executable, command, encoding="utf-8", timeout=20, dimensions=(40, 160))
    child.delaybeforesend = None  # keys as fast as a person's key repeat
    return child, config


def keys(child, text: str, then: str | None = None):
    for key in [text] if len(text) == 1 or text.startswith("\x1b") else list(text):
        child.send(key)
        time.sleep(0.02)
    if then:
        child.expect_exact(then)


def test_a_person_calibrates_the_car_and_car_toml_keeps_its_comments(tmp_path, wire):
    wire.erpm_per_duty = 46140.0  # the virtual motor: 0.05 duty → 2307 ERPM
    child, config = start(tmp_path, wire)
    before = config.read_text()
    child.expect_exact("Step 1/5")
    for _ in range(4):
        keys(child, LEFT)  # 0.5304 → 0.5104
    keys(child, "\n", "servo 0.510")
    child.expect_exact("Step 2/5")
    keys(child, "[[[[[")  # 0.2604
    keys(child, LEFT)
    keys(child, LEFT)  # 0.2504
    keys(child, "\n", "servo 0.250")
    child.expect_exact("Step 3/5")
    keys(child, "]]]]]]]]]]", None)  # 0.7504
    keys(child, "\n", "servo 0.750")
    child.expect_exact("diameter in metres")
    keys(child, "2.0\n")
    child.expect_exact("wheelbase")
    keys(child, "\n")
    child.expect_exact("Hold the space bar")
    still_before_driving = time.monotonic()
    assert not wire.moving()  # four steps, the servo moving, the motor never
    for _ in range(60):  # held for ~1.8 s: the key repeats
        child.send(" ")
        time.sleep(0.03)
    time.sleep(0.7)
    let_go = time.monotonic()
    keys(child, "\n")
    child.expect(r"drove ([0-9.]+) s: ([0-9.]+) ERPM·s")
    driven_s, erpm_s = float(child.match.group(1)), float(child.match.group(2))
    assert 1.6 < driven_s < 2.6 and erpm_s == pytest.approx(2307 * driven_s, rel=0.1)
    keys(child, f"{erpm_s / 5000:.5f}\n")  # the distance that makes 5000 ERPM per m/s
    child.expect_exact("Write these into")
    keys(child, "y", "wrote")
    child.expect(pexpect.EOF)

    config_after = load_config(config)
    steering = config_after.steering
    assert (steering.servo_offset, steering.servo_min, steering.servo_max) == (0.5104, 0.2504, 0.7504)
    assert steering.servo_gain == pytest.approx((0.2504 - 0.5104) / math.atan(0.33 / 1.0), abs=1e-4)
    assert config_after.speed.erpm_per_m_s == pytest.approx(5000, rel=1e-3)
    changed = [
        (a, b) for a, b in zip(before.splitlines(), config.read_text().splitlines(), strict=True) if a != b
    ]
    assert len(changed) == 5 and all("#" not in a or a.split("#")[1] == b.split("#")[1] for a, b in changed)
    moving = [when for when, duty in wire.of("duty") if duty > 0]
    assert moving and still_before_driving < min(moving) and max(moving) < let_go
    assert max(duty for _, duty in wire.of("duty")) == pytest.approx(0.05)
    assert wire.ends_stopped()


def test_quitting_stops_the_car_and_writes_nothing(tmp_path, wire):
    child, config = start(tmp_path, wire)
    before = config.read_text()
    child.expect_exact("Step 1/5")
    keys(child, LEFT)
    keys(child, "q")
    child.expect_exact("stopped; nothing written")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 1 and config.read_text() == before
    assert wire.wait_for(lambda w: w.ends_stopped(), 2.0) and not wire.moving()


def test_a_speed_step_above_the_duty_cap_is_refused(tmp_path, wire):
    config = tmp_path / "car.toml"
    shutil.copy("runtime/deploy/car.toml", config)
    command = ["-m", "runtime.calibrate", "--config", str(config), "--port", wire.port, "--duty", "0.5"]
    child = pexpect.spawn(sys.executable, command, encoding="utf-8", timeout=20)
    child.expect(re.escape("--duty 0.5: allowed above 0 and at most safety.max_duty = 0.2"))
    child.expect(pexpect.EOF)
    assert wire.messages == []


def test_a_vesc_that_would_keep_its_last_command_is_never_driven_by_calibration(tmp_path, wire):
    wire.timeout_ms = 1000  # the firmware's default
    child, config = start(tmp_path, wire)
    before = config.read_text()
    child.expect_exact("keeps its last command for 1000 ms")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 2 and config.read_text() == before
    assert not wire.moving() and wire.ends_stopped()
