"""A human driver on a gamepad (python-evdev events), in the loop in place of the model."""

from __future__ import annotations

import pytest
from evdev import AbsInfo, InputEvent, ecodes

from edge.preprocess import FrameSpec
from runtime.config import TeleopSettings, load_config
from runtime.errors import GamepadError
from runtime.gamepad import Gamepad
from runtime.loop import DriveLoop, StopRequest
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc
from tests.support import FakeSource


class FakePad:
    """What evdev.InputDevice offers the teleop: absinfo() and a non-blocking read()."""

    def __init__(self):
        self.pending: list[InputEvent] = []

    def absinfo(self, code):
        return AbsInfo(value=0, min=0, max=255, fuzz=0, flat=0, resolution=0)

    def push(self, kind, code, value):
        self.pending.append(InputEvent(0, 0, kind, code, value))

    def read(self):
        if not self.pending:
            raise BlockingIOError
        events, self.pending = self.pending, []
        return iter(events)


def test_stick_trigger_and_deadman_map_to_steering_and_throttle():
    pad = FakePad()
    with Gamepad(TeleopSettings(device="fake"), device=pad) as teleop:
        stick_trigger_and_deadman(pad, teleop)


def stick_trigger_and_deadman(pad, teleop):
    assert teleop.step(None) == pytest.approx(0.0, abs=0.002) and teleop.throttle == 0.0
    pad.push(ecodes.EV_ABS, ecodes.ABS_X, 255)  # stick full right
    pad.push(ecodes.EV_ABS, ecodes.ABS_RZ, 128)  # trigger half way, dead-man not held
    assert teleop.step(None) == pytest.approx(-0.34) and teleop.throttle == 0.0
    pad.push(ecodes.EV_KEY, ecodes.BTN_TR, 1)
    assert teleop.step(None) == pytest.approx(-0.34)
    assert teleop.throttle == pytest.approx(128 / 255)
    pad.push(ecodes.EV_KEY, ecodes.BTN_TR, 0)  # let go: the car stops
    teleop.step(None)
    assert teleop.throttle == 0.0


def test_unknown_axis_name_is_refused():
    with pytest.raises(GamepadError, match="unknown input code 'ABS_NOPE'"):
        Gamepad(TeleopSettings(device="fake", steering_axis="ABS_NOPE"), device=FakePad())


def test_teleop_drives_the_loop_with_the_trigger_as_speed(wire):
    pad = FakePad()
    pad.push(ecodes.EV_KEY, ecodes.BTN_TR, 1)
    pad.push(ecodes.EV_ABS, ecodes.ABS_RZ, 255)
    pad.push(ecodes.EV_ABS, ecodes.ABS_X, 0)  # full left
    config = load_config(None, {"output.summary_s": 0.0, "safety.arm_frames": 2, "speed.duty": 0.2})
    spec = FrameSpec(raw_width=424, raw_height=240, downscale=2)
    vesc = Vesc(wire.port, config.steering, config.speed)
    with Gamepad(config.teleop, device=pad) as teleop, vesc:
        DriveLoop(FakeSource(spec), teleop, vesc, config, Telemetry(), stop=StopRequest()).run(max_steps=6)
    assert wire.wait_for(lambda w: len(w.of("duty")) >= 8)  # opening stop, 6 steps, closing stop
    assert wire.wait_for(lambda w: w.ends_stopped(config.steering.neutral_servo), 2.0)
    duty = [d for _, d in wire.of("duty")]
    assert 0.2 in duty
    servo = [s for _, s in wire.of("servo")]
    # Full left: +0.34 rad, servo −1.2135 · 0.34 + 0.5304 = 0.118, clamped to 0.15.
    assert min(servo) == pytest.approx(0.15)
