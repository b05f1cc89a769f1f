"""The drive loop against a VESC on a pseudo-terminal: mapping, arming and every way out."""

from __future__ import annotations

import threading
import time

import pytest

from edge.preprocess import FrameSpec
from runtime.config import load_config
from runtime.errors import UnsafeOutput
from runtime.loop import DriveLoop, StopRequest
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc
from tests.support import FakeSource, ScriptedPolicy

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)
NEUTRAL = 0.5304
STOP_WITHIN_S = 0.150


def make_loop(wire, source, policy, **overrides):
    settings = {"output.summary_s": 0.0, "safety.arm_frames": 3, "speed.duty": 0.1, **overrides}
    config = load_config(None, settings)
    vesc = Vesc(wire.port, config.steering, config.speed)
    return DriveLoop(source, policy, vesc, config, Telemetry(), stop=StopRequest()), vesc


def commands_on_the_wire(wire) -> list[tuple[float, float]]:
    """(duty, servo) pairs as sent (each write carries both), stops (0, neutral) left out."""
    pairs = zip((d for _, d in wire.of("duty")), (s for _, s in wire.of("servo")), strict=False)
    return [(d, s) for d, s in pairs if not (d == 0.0 and abs(s - NEUTRAL) < 1e-3)]


def test_commands_follow_the_mapping_clamps_and_arming(wire):
    # No value maps to the neutral servo, so driving commands and stops stay apart.
    steering = [0.02, 0.1, -0.1, 0.2, -0.5, 1.0, 0.05, 0.05]
    loop, vesc = make_loop(wire, FakeSource(SPEC), ScriptedPolicy(steering))
    with vesc:
        result = loop.run(max_steps=len(steering))
    assert result.steps == len(steering)
    assert wire.wait_for(lambda w: len(commands_on_the_wire(w)) >= len(steering))
    commands = commands_on_the_wire(wire)
    expected_servo = [min(max(-1.2135 * s + 0.5304, 0.15), 0.85) for s in steering]
    assert [s for _, s in commands] == pytest.approx(expected_servo, abs=1e-3)
    assert expected_servo[4] == 0.85 and expected_servo[5] == 0.15  # both clamps exercised
    assert [d for d, _ in commands] == [0.0] * 3 + [0.1] * (len(steering) - 3)  # armed after 3
    assert wire.wait_for(lambda w: w.ends_stopped(NEUTRAL), 2.0)


def test_commands_arrive_at_the_frame_rate(wire):
    loop, vesc = make_loop(wire, FakeSource(SPEC, fps=30), ScriptedPolicy([0.0]))
    with vesc:
        loop.run(max_steps=30)
    times = [when for when, _ in wire.of("servo")][1:31]
    rate = (len(times) - 1) / (times[-1] - times[0])
    assert 20 <= rate <= 33


def test_frame_number_gaps_are_counted_as_drops(wire):
    loop, vesc = make_loop(wire, FakeSource(SPEC, skip_every=5), ScriptedPolicy([0.0]))
    with vesc:
        result = loop.run(max_steps=20)
    assert result.drops == 4
    assert int(loop.telemetry.recent(20)["drops"].sum()) == 4


def stop_delay(wire, event_time: float) -> float:
    assert wire.wait_for(lambda w: w.first_stop_after(event_time, NEUTRAL) is not None, 2.0)
    return wire.first_stop_after(event_time, NEUTRAL) - event_time


def run_until_armed_then(wire, loop, vesc, action):
    """Runs the loop in a thread; once the car moves, `action()` returns the event time."""
    errors = []

    def target():
        try:
            loop.run()
        except Exception as error:  # noqa: BLE001 - the test inspects it
            errors.append(error)

    with vesc:
        thread = threading.Thread(target=target)
        thread.start()
        assert wire.wait_for(lambda w: any(d > 0 for _, d in w.of("duty")), 5.0)
        event_time = action()
        thread.join(timeout=5)
    assert not thread.is_alive()
    return event_time, errors


def test_exception_in_the_policy_stops_the_car(wire):
    policy = ScriptedPolicy([0.1], raise_at=10)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy)
    started = []
    event_time, errors = run_until_armed_then(
        wire, loop, vesc, lambda: started.append(time.monotonic()) or 0.0
    )
    assert errors and "injected policy failure" in str(errors[0])
    last_drive = max(when for when, duty in wire.of("duty") if duty > 0)
    assert stop_delay(wire, last_drive) <= STOP_WITHIN_S
    assert wire.wait_for(lambda w: w.ends_stopped(NEUTRAL), 2.0)


def test_nan_steering_stops_the_car_and_raises(wire):
    policy = ScriptedPolicy([0.1] * 8 + [float("nan")])
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy)
    _, errors = run_until_armed_then(wire, loop, vesc, lambda: 0.0)
    assert errors and isinstance(errors[0], UnsafeOutput)
    assert policy.resets >= 1
    last_drive = max(when for when, duty in wire.of("duty") if duty > 0)
    assert stop_delay(wire, last_drive) <= STOP_WITHIN_S
    assert wire.wait_for(lambda w: w.ends_stopped(NEUTRAL), 2.0)


def test_stalled_source_stops_the_car_resets_and_keeps_waiting(wire):
    source = FakeSource(SPEC, stall_after=10)
    policy = ScriptedPolicy([0.1])
    loop, vesc = make_loop(wire, source, policy)

    def stall_then_stop():
        assert wire.wait_for(lambda w: source.reopened >= 2, 5.0)  # once a second while silent
        loop.stop.set("test")
        return 0.0

    run_until_armed_then(wire, loop, vesc, stall_then_stop)
    last_drive = max(when for when, duty in wire.of("duty") if duty > 0)
    assert stop_delay(wire, last_drive) <= STOP_WITHIN_S  # 100 ms frame timeout, then stop
    assert policy.resets >= 1 and source.reopened >= 2
    assert wire.wait_for(lambda w: w.ends_stopped(NEUTRAL), 2.0)


def test_watchdog_stops_a_hung_loop_and_the_loop_rearms(wire):
    policy = ScriptedPolicy([0.1], hang_at=12, hang_s=0.6)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy, **{"safety.stale_ms": 100})
    with vesc:
        thread = threading.Thread(target=loop.run, kwargs={"max_steps": 30})
        thread.start()
        thread.join(timeout=10)
    duty = wire.of("duty")
    last_before_hang = max(when for when, d in duty if d > 0 and when < duty[0][0] + 0.6)
    assert stop_delay(wire, last_before_hang) <= STOP_WITHIN_S
    # After the hang, the loop waits for 3 valid frames again before it drives.
    after = [d for when, d in duty if when > last_before_hang + 0.5]
    assert after[:3] == [0.0, 0.0, 0.0] and 0.1 in after
