"""One run as edge-run makes it (the session): the signal handlers on their own, and what a
session refuses before the VESC opens."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from edge.preprocess import FrameSpec
from runtime.config import load_config
from runtime.loop import StopRequest
from runtime.session import run_session, stop_on_signals
from runtime.vesc import Vesc
from tests.support import FakeSource, ScriptedPolicy, assert_stopped_for_good

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def test_a_signal_stops_the_car_at_once_even_while_the_loop_is_busy(wire):
    # The step hangs for a second: the loop's own way out comes late, the watchdog (200 ms)
    # too. Only the signal handler can stop the car within 50 ms.
    config = load_config(None, {"safety.require_arm": False, "safety.stale_ms": 200, "speed.duty": 0.1})
    policy = ScriptedPolicy([0.1], hang_at=20, hang_s=1.0)
    sent = {}

    def signal_during_the_hang():
        while policy.calls <= 20:
            time.sleep(0.005)
        time.sleep(0.02)
        sent["at"] = time.monotonic()
        os.kill(os.getpid(), signal.SIGUSR1)

    threading.Thread(target=signal_during_the_hang, daemon=True).start()
    outcome = run_session(config, policy, FakeSource(SPEC), wire.port, say=lambda *a: None)
    assert outcome.result.reason == "signal SIGUSR1"
    assert wire.stop_delay(sent["at"]) <= 0.05
    assert_stopped_for_good(wire, sent["at"])


def test_a_signal_halfway_through_a_command_does_not_let_that_command_follow_the_stop(wire):
    config = load_config(None, {"speed.duty": 0.1})
    stop = StopRequest()
    with Vesc(wire.port, config.steering, config.speed) as vesc, stop_on_signals(stop, vesc):
        vesc.allow_motion(vesc.stops)
        # The main thread holds the port's lock, as in the middle of a write, when the signal
        # comes: the handler runs right there; the stop must wait, and nothing may move after.
        with vesc._lock:
            os.kill(os.getpid(), signal.SIGUSR2)
            time.sleep(0.01)
            command = vesc.drive(0.0, moving=True)
        assert stop.reason == "signal SIGUSR2" and command.duty == 0.0
        assert wire.wait_for(lambda w: w.first_stop_after(0) is not None and w.ends_stopped(), 1.0)
    assert not wire.moving()


def test_the_handlers_of_before_come_back_after_the_session(wire):
    before = signal.getsignal(signal.SIGHUP)
    config = load_config(None, {"safety.require_arm": False})
    run_session(config, ScriptedPolicy([0.0]), FakeSource(SPEC), wire.port, max_steps=3, say=lambda *a: None)
    assert signal.getsignal(signal.SIGHUP) is before


def test_a_source_the_driver_refuses_never_opens_the_vesc(wire):
    class Refusing(ScriptedPolicy):
        def check_source(self, info):
            from runtime.errors import ModelMismatch

            raise ModelMismatch("the model takes other frames")

    config = load_config(None, {"safety.require_arm": False})
    with pytest.raises(Exception, match="the model takes other frames"):
        run_session(config, Refusing([0.0]), FakeSource(SPEC), wire.port, say=lambda *a: None)
    time.sleep(0.05)
    assert wire.messages == []


@pytest.mark.parametrize("timeout_ms", [0, 5000])
def test_a_vesc_whose_own_timeout_is_never_or_long_is_refused_unless_a_reason_is_given(timeout_ms):
    from runtime.errors import ConfigError
    from tests.support import RawVesc

    with RawVesc() as wire:
        wire.timeout_ms = timeout_ms
        config = load_config(None, {"safety.require_arm": False})
        with pytest.raises(ConfigError, match="the VESC keeps its last command"):
            run_session(config, ScriptedPolicy([0.0]), FakeSource(SPEC), wire.port, max_steps=3, say=print)
        said = []
        lifted = {"vesc_timeout": "bench test"}
        config = load_config(None, {"safety.require_arm": False, "safety.beyond_caps": lifted})
        run_session(config, ScriptedPolicy([0.0]), FakeSource(SPEC), wire.port, max_steps=3,
                    say=lambda *a: None, warn=said.append)  # fmt: skip
        assert any("safety.beyond_caps.vesc_timeout: bench test" in line for line in said)
        assert wire.ends_stopped()


def test_no_guard_is_refused_on_a_real_port(monkeypatch, wire):
    from runtime.errors import ConfigError

    monkeypatch.setattr("runtime.session.is_virtual_vesc", lambda port: False)
    config = load_config(None, {"safety.guard": False})
    with pytest.raises(ConfigError, match="safety.guard = false is for the simulator"):
        run_session(config, ScriptedPolicy([0.0]), FakeSource(SPEC), wire.port, max_steps=3, say=print)


def test_a_real_vesc_bridged_onto_a_pseudo_terminal_is_no_practice(wire, tmp_path):
    """socat or ser2net put a real VESC behind a pty: only a virtual VESC of this process or its
    parent lets safety.require_arm = false through."""
    import subprocess
    import sys

    from runtime.errors import ConfigError
    from runtime.session import is_virtual_vesc

    assert is_virtual_vesc(wire.port)  # the test's own, as the simulator's is the simulator's
    assert not is_virtual_vesc("/dev/null") and not is_virtual_vesc(None)
    # A pty held by an unrelated process (as a bridge would hold it).
    script = "import os, sys, time; m, s = os.openpty(); print(os.ttyname(s), flush=True); time.sleep(30)"
    bridge = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                              start_new_session=True)  # fmt: skip
    try:
        bridged = bridge.stdout.readline().strip()
        assert bridged.startswith("/dev/pts/") and not is_virtual_vesc(bridged)
        config = load_config(None, {"safety.require_arm": False})
        with pytest.raises(ConfigError, match="safety.require_arm = false is for the simulator"):
            run_session(config, ScriptedPolicy([0.0]), FakeSource(SPEC), bridged, max_steps=3, say=print)
    finally:
        bridge.kill()
        bridge.wait()


def test_the_cars_servo_range_binds_a_model_that_asks_for_more_and_it_is_said(wire):
    """One clamp, the car's calibration's: a model's ±1 rad does not pass for what the car turns."""
    config = load_config(None, {"safety.require_arm": False})
    said = []
    outcome = run_session(config, ScriptedPolicy([0.9, -0.9, 0.1]), FakeSource(SPEC), wire.port, max_steps=3,
                          say=said.append)  # fmt: skip
    assert config.steering.limits_rad == (-0.2634, 0.3135)
    assert any("steering held to -0.263 … +0.314 rad" in line and "may ask -1.000 … +1.000" in line
               for line in said)  # fmt: skip
    assert list(outcome.telemetry["steering_rad"]) == pytest.approx([0.3135, -0.2634, 0.1], abs=1e-6)


def _holders(path) -> int:
    """How many of this process's descriptors are open on `path`."""
    fds = os.listdir("/proc/self/fd")
    return sum(1 for fd in fds if os.path.realpath(f"/proc/self/fd/{fd}") == str(path))


def test_the_cores_are_held_awake_while_driving_and_released_after(wire, tmp_path, monkeypatch):
    """model.hold_cores_awake: the PM QoS request (0 µs) is written and held for the whole drive,
    and let go when the run ends; off, nothing is requested; where it cannot be made, it is said."""
    import struct

    import runtime.session as session

    request = tmp_path / "cpu_dma_latency"
    request.write_bytes(b"")
    monkeypatch.setattr(session, "CPU_LATENCY_FILE", request)
    seen = []

    class Watching(ScriptedPolicy):
        def step(self, frameset) -> float:
            seen.append(_holders(request))
            return super().step(frameset)

    config = load_config(None, {"safety.require_arm": False})
    run_session(config, Watching([0.0]), FakeSource(SPEC), wire.port, max_steps=5, say=lambda *a: None)
    assert seen and all(held == 1 for held in seen) and _holders(request) == 0
    assert struct.unpack("<i", request.read_bytes()) == (0,)

    seen.clear()
    request.write_bytes(b"")
    config = load_config(None, {"safety.require_arm": False, "model.hold_cores_awake": False})
    run_session(config, Watching([0.0]), FakeSource(SPEC), wire.port, max_steps=5, say=lambda *a: None)
    assert seen and not any(seen) and request.read_bytes() == b""

    said = []
    monkeypatch.setattr(session, "CPU_LATENCY_FILE", tmp_path / "missing" / "cpu_dma_latency")
    config = load_config(None, {"safety.require_arm": False})
    run_session(config, ScriptedPolicy([0.0]), FakeSource(SPEC), wire.port, max_steps=3, say=said.append)
    assert any("cores not held out of deep idle" in line for line in said)
