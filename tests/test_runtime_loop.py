"""The drive loop against a VESC on a pseudo-terminal: mapping, arming, and every way out,
each safety layer on its own (the others held back so that they cannot hide it)."""

from __future__ import annotations

import ctypes
import threading
import time

import numpy as np
import pytest

from edge.preprocess import FrameSpec
from runtime.arming import Arming
from runtime.config import load_config
from runtime.errors import SafetyFault, UnsafeOutput
from runtime.loop import DriveLoop, LoopOptions, StopRequest
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc
from runtime.watchdog import Watchdog
from tests.support import NEUTRAL, STOP_WITHIN_S, FakeSource, ScriptedPolicy, assert_stopped_for_good

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def make_loop(wire, source, policy, **overrides):
    settings = {
        "output.summary_s": 0.0,
        "safety.arm_frames": 3,
        "speed.duty": 0.1,
        "safety.require_arm": False,
    }
    config = load_config(None, {**settings, **overrides})
    vesc = Vesc(wire.port, config.steering, config.speed)
    return DriveLoop(source, policy, vesc, config, Arming.of(config.safety), Telemetry(), StopRequest()), vesc


def commands_on_the_wire(wire) -> list[tuple[float, float]]:
    """(duty, servo) pairs as sent (each write carries both), stops (0, neutral) left out."""
    pairs = zip((d for _, d in wire.of("duty")), (s for _, s in wire.of("servo")), strict=False)
    return [(d, s) for d, s in pairs if not (d == 0.0 and abs(s - NEUTRAL) < 1e-3)]


def run_in_thread(loop, max_steps=None):
    errors = []

    def target():
        try:
            loop.run(max_steps)
        except Exception as error:  # noqa: BLE001 - the test inspects it
            errors.append(error)

    thread = threading.Thread(target=target)
    thread.start()
    return thread, errors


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
    assert wire.wait_for(lambda w: w.ends_stopped(), 2.0)


def test_the_models_steering_limits_hold_on_every_command(wire):
    loop, vesc = make_loop(wire, FakeSource(SPEC), ScriptedPolicy([0.3, -0.3, 0.05]))
    loop.steering_limits_rad = (-0.1, 0.2)
    with vesc:
        loop.run(max_steps=3)
    assert wire.wait_for(lambda w: len(commands_on_the_wire(w)) >= 3)
    servo = [s for _, s in commands_on_the_wire(wire)]
    assert servo == pytest.approx([0.5304 - 1.2135 * a for a in (0.2, -0.1, 0.05)], abs=1e-3)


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


def test_the_loop_stops_the_car_on_its_way_out_before_the_port_closes(wire):
    # The Vesc context would stop the car too, but later: this checks the loop's own stop.
    loop, vesc = make_loop(wire, FakeSource(SPEC), ScriptedPolicy([0.1]))
    with vesc:
        loop.run(max_steps=10)
        ended_at = time.monotonic()
        assert wire.wait_for(lambda w: w.moving(), 1.0)
        assert wire.stop_delay(ended_at - 0.02) <= STOP_WITHIN_S
        assert wire.ends_stopped()


def test_exception_in_the_policy_stops_the_car(wire):
    loop, vesc = make_loop(wire, FakeSource(SPEC), ScriptedPolicy([0.1], raise_at=10))
    with vesc:
        thread, errors = run_in_thread(loop)
        thread.join(5)
        assert errors and "injected policy failure" in str(errors[0])
        last_drive = max(when for when, duty in wire.of("duty") if duty > 0)
        assert_stopped_for_good(wire, last_drive)


def test_nan_steering_stops_the_car_and_raises(wire):
    policy = ScriptedPolicy([0.1] * 8 + [float("nan")])
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy)
    with vesc:
        thread, errors = run_in_thread(loop)
        thread.join(5)
        assert errors and isinstance(errors[0], UnsafeOutput) and policy.resets >= 1
        assert_stopped_for_good(wire, max(when for when, duty in wire.of("duty") if duty > 0))


def test_stalled_source_stops_the_car_resets_and_keeps_waiting(wire):
    source = FakeSource(SPEC, stall_after=10)
    policy = ScriptedPolicy([0.1])
    loop, vesc = make_loop(wire, source, policy, **{"safety.stale_ms": 200})
    with vesc:
        thread, _ = run_in_thread(loop)
        assert wire.wait_for(lambda w: source.reopened >= 2, 5.0)  # once a second while silent
        loop.stop.set("test")
        thread.join(5)
    last_drive = max(when for when, duty in wire.of("duty") if duty > 0)
    assert_stopped_for_good(wire, last_drive)  # the 100 ms frame timeout, then the loop's stop
    assert policy.resets >= 1 and "camera stalled" in loop.arming.reason


def test_the_watchdog_stops_a_hung_loop(wire):
    policy = ScriptedPolicy([0.1], hang_at=12, hang_s=0.6)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy, **{"safety.stale_ms": 100})
    with vesc:
        loop.run(max_steps=14)
        duty = wire.of("duty")
        last_before_hang = max(when for when, d in duty if d > 0 and when < duty[0][0] + 0.6)
        assert wire.stop_delay(last_before_hang) <= STOP_WITHIN_S


def test_after_the_watchdog_a_car_that_needs_a_person_stays_stopped(wire):
    policy = ScriptedPolicy([0.1], hang_at=12, hang_s=0.4)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy, **{"safety.require_arm": True})
    with vesc:
        thread, _ = run_in_thread(loop, max_steps=40)
        while not loop.arming.armed and thread.is_alive():
            loop.arming.request("the test", timeout_s=0.1)
        thread.join(10)
    assert "watchdog" in loop.arming.reason
    moved_at = min(when for when, duty in wire.of("duty") if duty > 0)
    assert all(duty == 0 for duty in wire.duty_after_stop(moved_at))  # 28 steps after it: no motion


def test_without_a_person_required_the_car_rearms_after_the_watchdog(wire):
    policy = ScriptedPolicy([0.1], hang_at=12, hang_s=0.6)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy, **{"safety.stale_ms": 100})
    with vesc:
        loop.run(max_steps=30)
    duty = wire.of("duty")
    last_before_hang = max(when for when, d in duty if d > 0 and when < duty[0][0] + 0.6)
    after = [d for when, d in duty if when > last_before_hang + 0.5]
    assert after[:3] == [0.0, 0.0, 0.0] and 0.1 in after  # 3 valid frames, then it moves again


def kill_thread(thread: threading.Thread) -> None:
    """Raises an exception inside `thread`, as if it failed."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident), ctypes.py_object(RuntimeError))


def test_a_failing_watchdog_stops_the_car_itself_even_while_the_loop_hangs(wire):
    policy = ScriptedPolicy([0.1], hang_at=12, hang_s=1.0)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy, **{"safety.stale_ms": 200})
    with vesc:
        thread, errors = run_in_thread(loop)
        assert wire.wait_for(lambda w: policy.calls > 12, 5.0)
        time.sleep(0.02)
        failed_at = time.monotonic()
        kill_thread(loop._watchdog._thread)
        # The loop hangs and the watchdog's stale limit is 200 ms: only its failure path acts.
        assert wire.stop_delay(failed_at) <= 0.05
        thread.join(5)
    assert errors and isinstance(errors[0], SafetyFault) and "the watchdog failed" in str(errors[0])
    assert all(duty == 0 for duty in wire.duty_after_stop(failed_at))


def test_the_loop_stops_when_the_watchdog_is_gone_without_a_word(wire, monkeypatch):
    # A watchdog thread that ends without stopping anything: only the loop's own check is left.
    monkeypatch.setattr(Watchdog, "_run", lambda self: None)
    loop, vesc = make_loop(wire, FakeSource(SPEC), ScriptedPolicy([0.1]))
    with vesc:
        thread, errors = run_in_thread(loop, max_steps=30)
        thread.join(5)
        assert errors and isinstance(errors[0], SafetyFault)
        assert "the watchdog thread is gone" in str(errors[0])
        assert wire.wait_for(lambda w: w.ends_stopped(), 1.0) and not wire.moving()


def test_the_watchdog_says_its_stop_again_while_the_loop_stays_silent(wire):
    policy = ScriptedPolicy([0.1], hang_at=10, hang_s=0.9)
    loop, vesc = make_loop(wire, FakeSource(SPEC), policy, **{"safety.stale_ms": 100})
    with vesc:
        loop.run(max_steps=12)
    duty = wire.of("duty")
    hang_started = max(when for when, d in duty if d > 0 and when < duty[0][0] + 0.9)
    stops = [when for when, d in duty if d == 0 and hang_started < when < hang_started + 0.85]
    assert len(stops) >= 3  # the first stop, then the same again every stale_ms or so


def test_a_vesc_that_stops_answering_stops_the_car_once_its_values_are_stale(wire):
    """The last good values must not stand in for a battery and fault check that no longer
    runs: a VESC that goes silent (or a line too noisy to read) stops the car, with why."""
    config = load_config(None, {"output.summary_s": 0.0, "safety.arm_frames": 3, "speed.duty": 0.1,
                                "safety.require_arm": False, "vesc.values_hz": 50.0,
                                "vesc.values_stale_ms": 150})  # fmt: skip
    vesc = Vesc(wire.port, config.steering, config.speed, values_hz=50.0, values_stale_ms=150)
    loop = DriveLoop(
        FakeSource(SPEC), ScriptedPolicy([0.05]), vesc, config, Arming.of(config.safety), Telemetry()
    )
    with vesc:
        thread, errors = run_in_thread(loop, max_steps=60)
        assert wire.wait_for(lambda w: w.moving() and vesc.reports.values is not None, 3.0)
        silent_s = time.monotonic()
        wire.answer = False
        assert wire.wait_for(lambda w: "no VESC values" in vesc.last_stop_reason, 2.0)
        assert "unwatched" in vesc.last_stop_reason
        thread.join(10)
    assert not errors
    assert wire.stop_delay(silent_s) <= 0.150 + STOP_WITHIN_S
    assert all(duty == 0 for duty in wire.duty_after_stop(silent_s))


def test_a_vesc_that_comes_back_with_an_unsafe_timeout_is_never_driven(wire):
    """A reconnect may bring another VESC (swapped, reflashed to the default 1000 ms): its
    timeout is asked again and the car does not move on it."""
    config = load_config(None, {"output.summary_s": 0.0, "safety.arm_frames": 3, "speed.duty": 0.1,
                                "safety.require_arm": False})  # fmt: skip
    vesc = Vesc(wire.port, config.steering, config.speed, reconnect_interval_s=0.0, safe_timeout=True)
    loop = DriveLoop(
        FakeSource(SPEC), ScriptedPolicy([0.05]), vesc, config, Arming.of(config.safety), Telemetry()
    )
    with vesc:
        thread, errors = run_in_thread(loop, max_steps=90)
        assert wire.wait_for(lambda w: w.moving(), 3.0)
        wire.vanish()
        wire.timeout_ms = 1000
        wire.replug()
        back_at = time.monotonic()
        assert wire.wait_for(lambda w: "keeps its last command for 1000 ms" in vesc.reports.fault(), 3.0)
        thread.join(10)
    assert not errors
    assert all(duty == 0 for duty in wire.duty_after(back_at))


@pytest.mark.parametrize("what", ["recording", "telemetry"])
def test_a_full_disk_ends_the_drive_with_why_and_the_exit_never_hangs(wire, tmp_path, what):
    """The writer's file is /dev/full (every write: ENOSPC): the writer thread must not die
    silently, nor its queue hold the loop or the exit."""
    from runtime.errors import RecordingFailed
    from runtime.record import EpisodeRecorder

    source = FakeSource(SPEC, fps=200)
    config = load_config(None, {"output.summary_s": 0.0, "safety.arm_frames": 3, "speed.duty": 0.1,
                                "safety.require_arm": False})  # fmt: skip
    vesc = Vesc(wire.port, config.steering, config.speed)
    telemetry_file = tmp_path / "run.telemetry"
    if what == "telemetry":
        telemetry_file.symlink_to("/dev/full")
    telemetry = Telemetry(telemetry_file if what == "telemetry" else None, capacity=512)
    recorder = None
    if what == "recording":
        recorder = EpisodeRecorder(tmp_path / "episodes", source.info, driver="model")
    loop = DriveLoop(
        source,
        ScriptedPolicy([0.05]),
        vesc,
        config,
        Arming.of(config.safety),
        telemetry,
        options=LoopOptions(recorder=recorder),
    )
    started = time.monotonic()
    with vesc, telemetry:
        if recorder is not None:
            recorder.__enter__()
            (recorder.directory / "chunk-00000.npz").symlink_to("/dev/full")
        with pytest.raises(RecordingFailed, match=f"{what} to .* failed: "):
            loop.run(max_steps=3000)
        if recorder is not None:
            recorder.__exit__(None, None, None)
    assert time.monotonic() - started < 10  # neither the loop's hand-over nor the exit waited on it
    assert wire.wait_for(lambda w: w.ends_stopped(), 2.0)


def test_frames_too_old_to_act_on_are_not_and_only_such_frames_stop_the_car_as_a_stall(wire):
    """A camera whose frames reach the host late (a USB link that backs up): by their own
    timestamps (a D4xx's global time), frames past camera.max_frame_age_ms move nothing."""
    from benchmarks.mock_devices import SoftwareCamera
    from runtime.realsense import RealSenseSource

    said = []
    config = load_config(None, {"output.summary_s": 0.0, "safety.arm_frames": 3, "speed.duty": 0.1,
                                "safety.require_arm": False, "camera.max_frame_age_ms": 100})  # fmt: skip
    camera = SoftwareCamera(SPEC, fps=30)
    vesc = Vesc(wire.port, config.steering, config.speed)
    with RealSenseSource(424, 240, 30, align_depth_to_color=False, device=camera.device) as source, vesc:
        loop = DriveLoop(source, ScriptedPolicy([0.05]), vesc, config, Arming.of(config.safety), Telemetry(),
                         print_fn=said.append)  # fmt: skip
        feed = camera.stream()
        thread, errors = run_in_thread(loop, max_steps=150)
        try:
            assert wire.wait_for(lambda w: w.moving(), 5.0)  # young frames: it drives
            late_at, sent, stalls = time.monotonic(), camera.sent, loop.result.stalls
            camera.late_ms = 150.0  # from now on every frame is 150 ms old when it arrives
            # a stall after the change, once the frame being sent at the change is out: from
            # here on no young frame is left to act on (on a loaded machine a read may also
            # time out before the late frames come: that stall stops the car as well)
            assert wire.wait_for(lambda w: camera.sent >= sent + 2 and loop.result.stalls > stalls, 3.0)
            stalled_at = time.monotonic()
            assert wire.stop_delay(late_at) <= 0.100 + 0.033 + STOP_WITHIN_S
            time.sleep(0.3)
            assert not any(duty != 0 for duty in wire.duty_after(stalled_at)) and wire.ends_stopped()
            camera.late_ms = 0.0
            thread.join(15)
        finally:
            loop.stop.set("the test is over")  # whatever failed: no loop left reading a stopped camera
            thread.join(10)
            feed.set()
    assert not errors and loop.result.late > 0
    assert any("past camera.max_frame_age_ms = 100: not acted on" in line for line in said)
    ages = loop.telemetry.recent(50)["frame_age_ms"]
    assert np.all(np.isfinite(ages)) and np.all(ages < 100)  # every frame acted on was young
