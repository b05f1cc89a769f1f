"""VESC messages and the serial actuator: bytes, mapping, stop, reconnect."""

from __future__ import annotations

import os

import pytest

from runtime.config import SpeedSettings, SteeringSettings
from runtime.errors import ActuatorError
from runtime.vesc import Vesc
from runtime.vesc_protocol import SetDuty, SetRpm, encode_duty, encode_erpm, encode_servo


def test_encoding_matches_the_vesc_protocol_examples():
    assert encode_servo(0.5).hex() == "02030c01f4e9cb03"
    assert encode_duty(0.1).hex() == "02050500002710ae1703"
    assert encode_erpm(4614 * 0.5)[2] == 8  # COMM_SET_RPM


def test_drive_returns_what_was_sent_after_clamping(wire):
    vesc = Vesc(wire.port, SteeringSettings(), SpeedSettings(mode="duty", duty=0.2))
    with vesc:
        command = vesc.drive(-1.0, moving=True)
        assert command.servo == 0.85 and command.duty == 0.2
        command = vesc.drive(0.1, moving=False)
        assert command.servo == pytest.approx(0.40905) and command.duty == 0.0
    assert wire.wait_for(lambda w: len(w.of("servo")) >= 4)
    assert [round(s, 3) for _, s in wire.of("servo")] == [0.53, 0.85, 0.409, 0.53]
    assert [d for _, d in wire.of("duty")] == [0.0, 0.2, 0.0, 0.0]


def test_erpm_mode_sends_rpm_while_moving(wire):
    vesc = Vesc(wire.port, SteeringSettings(), SpeedSettings(mode="erpm", speed_m_s=0.5))
    with vesc:
        command = vesc.drive(0.0, moving=True)
    assert command.erpm == pytest.approx(2307.0) and command.duty == 0.0
    assert wire.wait_for(lambda w: any(isinstance(m, SetRpm) for _, m in w.snapshot()))
    rpm = [m.erpm for _, m in wire.snapshot() if isinstance(m, SetRpm)]
    assert rpm == [2307]


def test_lost_port_reconnects_and_sends_zero_duty_first(wire):
    vesc = Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), reconnect_interval_s=0.0)
    with vesc:
        assert vesc.drive(0.0, moving=True) is not None
        assert wire.wait_for(lambda w: len(w.of("duty")) >= 2)  # opening stop + that drive
        os.close(vesc._port.fd)  # the cable is pulled: the next write fails
        assert vesc.drive(0.0, moving=True) is None
        assert not vesc.connected
        before = len(wire.snapshot())
        command = vesc.drive(0.0, moving=True)
        assert command is not None and vesc.reconnects == 1
    assert wire.wait_for(lambda w: len(w.snapshot()) >= before + 4)  # stop pair, then drive pair
    after = [m for _, m in wire.snapshot()[before:]]
    assert isinstance(after[0], SetDuty) and after[0].duty == 0  # stop first, then drive


def test_missing_port_is_an_actuator_error_naming_it():
    with pytest.raises(ActuatorError, match="VESC port /dev/does-not-exist: cannot open"):
        Vesc("/dev/does-not-exist", SteeringSettings(), SpeedSettings()).__enter__()


def test_after_closing_nothing_reopens_the_port(wire):
    vesc = Vesc(wire.port, SteeringSettings(), SpeedSettings(), reconnect_interval_s=0.0)
    with vesc:
        pass
    assert wire.wait_for(lambda w: len(w.of("servo")) >= 2)  # the opening and the closing stop
    count = len(wire.snapshot())
    assert vesc.stop() is False and vesc.drive(0.0, moving=True) is None  # e.g. a late signal
    assert not vesc.connected and len(wire.snapshot()) == count
