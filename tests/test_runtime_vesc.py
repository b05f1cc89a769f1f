"""The serial actuator against a pseudo-terminal decoded from the raw bytes: mapping, the stop
latch, reconnects, write timeouts, an exclusive port, the VESC's own report, the sink."""

from __future__ import annotations

import fcntl
import os
import struct
import time

import pytest
import serial

from runtime.config import SpeedSettings, SteeringSettings
from runtime.errors import ActuatorError
from runtime.vesc import Vesc
from tests.support import RawVesc, assert_stopped_for_good


def open_vesc(wire, **speed) -> Vesc:
    return Vesc(
        wire.port, SteeringSettings(), SpeedSettings(**{"duty": 0.1, **speed}), reconnect_interval_s=0.0
    )


def test_drive_returns_what_was_sent_after_clamping(wire):
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(mode="duty", duty=0.2)) as vesc:
        assert vesc.allow_motion(vesc.stops)
        command = vesc.drive(-1.0, moving=True)
        assert command.servo == 0.85 and command.duty == 0.2
        command = vesc.drive(0.1, moving=False)
        assert command.servo == pytest.approx(0.40905) and command.duty == 0.0
    assert wire.wait_for(lambda w: len(w.of("servo")) >= 4)
    assert [round(s, 3) for _, s in wire.of("servo")] == [0.53, 0.85, 0.409, 0.53]
    assert [d for _, d in wire.of("duty")] == [0.0, 0.2, 0.0, 0.0]


def test_nothing_moves_before_motion_is_allowed_and_every_stop_latches(wire):
    with open_vesc(wire) as vesc:
        assert vesc.drive(0.0, moving=True).duty == 0.0  # not allowed yet
        assert vesc.allow_motion(vesc.stops) and vesc.drive(0.0, moving=True).duty == 0.1
        seen = vesc.stops
        vesc.stop("a person's STOP")
        assert vesc.last_stop_reason == "a person's STOP"
        assert vesc.drive(0.0, moving=True).duty == 0.0  # latched until allowed again
        assert not vesc.allow_motion(seen)  # a stop came after what the caller saw: refused
        assert vesc.drive(0.0, moving=True).duty == 0.0
        assert vesc.allow_motion(vesc.stops) and vesc.drive(0.0, moving=True).duty == 0.1


def test_erpm_mode_sends_rpm_while_moving(wire):
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(mode="erpm", speed_m_s=0.5)) as vesc:
        vesc.allow_motion(vesc.stops)
        command = vesc.drive(0.0, moving=True)
    assert command.erpm == pytest.approx(2307.0) and command.duty == 0.0
    assert wire.wait_for(lambda w: w.of("erpm"))
    assert [erpm for _, erpm in wire.of("erpm")] == [2307]


def test_braking_on_stop_sends_a_brake_current_after_zero_duty(wire):
    with open_vesc(wire, stop="brake", brake_current_a=3.0) as vesc:
        vesc.stop("test")
    assert wire.wait_for(lambda w: len(w.of("brake")) >= 3)  # opening, this and the closing stop
    assert {value for _, value in wire.of("brake")} == {3.0} and wire.ends_stopped()


def test_leaving_the_context_stops_the_car(wire):
    with open_vesc(wire) as vesc:
        vesc.allow_motion(vesc.stops)
        vesc.drive(0.2, moving=True)
        assert wire.wait_for(lambda w: w.moving())
        left_at = time.monotonic()
    assert vesc.final_stop_delivered
    assert_stopped_for_good(wire, left_at)


def test_a_final_stop_that_cannot_be_delivered_is_said():
    with RawVesc() as wire:
        vesc = open_vesc(wire).__enter__()
        wire.vanish()  # the cable is pulled while driving
        vesc.__exit__(None, None, None)
    assert not vesc.final_stop_delivered


def test_lost_port_reconnects_sends_a_stop_first_and_latches(wire):
    with open_vesc(wire) as vesc:
        vesc.allow_motion(vesc.stops)
        assert vesc.drive(0.0, moving=True).duty == 0.1
        wire.vanish()  # the cable is pulled: the next write fails
        assert vesc.drive(0.0, moving=True) is None and not vesc.link.connected
        assert vesc.last_stop_reason.startswith("VESC port lost")
        wire.replug()
        before = len(wire.messages)
        command = vesc.drive(0.2, moving=True)
        assert command is not None and command.duty == 0.0  # back, but latched: not moving
        assert vesc.last_stop_reason == "VESC port reconnected"
    assert wire.wait_for(lambda w: len(w.messages) >= before + 6)
    after = [(kind, round(value, 3)) for _, kind, value in wire.messages[before:]]
    assert after[:2] == [("duty", 0.0), ("servo", 0.53)]  # stop first
    assert {kind for kind, _ in after[2:4]} == {"id0", "id17"}  # then: who are you, what is your timeout?
    assert after[4:6] == [("duty", 0.0), ("servo", 0.287)]


def test_a_stop_is_never_refused_by_the_reconnect_lockout(wire):
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(), reconnect_interval_s=60.0) as vesc:
        wire.vanish()
        assert vesc.drive(0.0, moving=False) is None  # down; no reconnect for a minute
        wire.replug()
        assert vesc.drive(0.0, moving=False) is None
        since = time.monotonic()
        assert vesc.stop("test") and vesc.link.connected  # but a stop reconnects at once
    assert wire.stop_delay(since) < 0.05


def test_a_write_timeout_discards_queued_commands_puts_the_stop_first_and_latches(wire):
    with open_vesc(wire) as vesc:
        vesc.allow_motion(vesc.stops)
        assert wire.wait_for(lambda w: w.of("servo"), 1.0)  # the opening stop was read
        wire.paused = True  # the VESC stops reading: the port's buffer fills
        for _ in range(3000):
            if vesc.drive(0.1, moving=True) is None:
                break
        else:
            pytest.fail("the writes never blocked")
        timed_out_at = time.monotonic()
        assert vesc.last_stop_reason.startswith("VESC port: a write timed out")
        assert vesc.drive(0.1, moving=True) is None or not vesc.may_move
        wire.paused = False
        assert wire.wait_for(lambda w: w.first_stop_after(timed_out_at) is not None, 2.0)
        assert wire.first_stop_after(timed_out_at) - timed_out_at < 0.15
        assert all(duty == 0 for duty in wire.duty_after_stop(timed_out_at))


# The guard's own timer stays out of the next two (5 s): they are about what the Vesc does once
# the guard's counter says it stopped the car, and a guard firing for real on a loaded machine
# would throw away the very commands they count.
IDLE_GUARD_MS = 5000


def test_after_the_guard_stopped_the_car_no_command_moves_it(wire):
    import struct

    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), guard_stale_ms=IDLE_GUARD_MS) as vesc:
        vesc.allow_motion(vesc.stops)
        vesc.beat(driving=True)  # the guard hears that the car drives before it does
        assert vesc.guard.current.wait_heard_driving(2.0)  # (a loaded machine: more than drive()'s 5 ms)
        assert vesc.drive(0.0, moving=True).duty == 0.1
        guard = vesc.guard.current
        assert wire.wait_for(lambda w: 0.1 in [duty for _, duty in w.of("duty")], 2.0)
        struct.pack_into("<I", guard._shared, 0, guard.fired + 1)  # as the guard counts a stop
        fired_at = time.monotonic()
        assert vesc.drive(0.0, moving=True).duty == 0.0
        assert vesc.last_stop_reason == "the guard stopped the car: edge-run was frozen"
        assert not vesc.allow_motion(vesc.stops - 1) and vesc.drive(0.0, moving=True).duty == 0.0
        # Read off the wire before leaving: at exit the guard discards what is still queued.
        assert wire.wait_for(lambda w: len(w.duty_after(fired_at)) >= 2, 5.0)
    assert all(duty == 0 for duty in wire.duty_after(fired_at))  # not even one on its way out


def test_a_command_that_crossed_the_guards_stop_is_followed_by_a_stop(wire):
    """Frozen between its last check and the write, edge-run wakes up to send a driving command
    after the guard's stop: it looks again once the bytes are out, and stops the car behind it."""
    import struct

    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), guard_stale_ms=IDLE_GUARD_MS) as vesc:
        vesc.allow_motion(vesc.stops)
        vesc.beat(driving=True)  # the guard hears that the car drives before it does
        assert vesc.guard.current.wait_heard_driving(2.0)  # (a loaded machine: more than drive()'s 5 ms)
        guard, write = vesc.guard.current, vesc.link.write

        def write_then_the_guard_fires(payload, force=False):
            delivered = write(payload, force)
            if payload != vesc._stop_bytes:
                struct.pack_into("<I", guard._shared, 0, guard.fired + 1)  # as the guard counts a stop
            return delivered

        vesc.link.write = write_then_the_guard_fires
        assert vesc.drive(0.0, moving=True).duty == 0.0  # what reached the car in the end
        assert vesc.last_stop_reason == "the guard stopped the car: edge-run was frozen"
        assert not vesc.may_move and vesc.link.stopped

        def after_the_command(w) -> list[float]:
            duties = [duty for _, duty in w.of("duty")]
            moving = [i for i, duty in enumerate(duties) if duty > 0]
            return duties[moving[0] + 1 :] if moving else []

        assert wire.wait_for(lambda w: len(after_the_command(w)) >= 1, 1.0)
        assert after_the_command(wire)[0] == 0.0  # the stop, right behind it


def test_a_second_holder_of_the_port_is_refused_by_name(wire):
    with open_vesc(wire):
        with pytest.raises(ActuatorError, match="is held by another program"):
            Vesc(wire.port, SteeringSettings(), SpeedSettings()).__enter__()
    with pytest.raises(serial.SerialException):  # edge-run holds it exclusively, for anyone
        with open_vesc(wire):
            serial.Serial(wire.port, 115200, exclusive=True)


def test_missing_port_is_an_actuator_error_naming_it():
    with pytest.raises(ActuatorError, match="VESC port /dev/does-not-exist: cannot open"):
        Vesc("/dev/does-not-exist", SteeringSettings(), SpeedSettings()).__enter__()


def test_after_closing_nothing_reopens_the_port(wire):
    with open_vesc(wire) as vesc:
        pass
    assert wire.wait_for(lambda w: len(w.of("servo")) >= 2)  # the opening and the closing stop
    count = len(wire.messages)
    assert vesc.stop() is False and vesc.drive(0.0, moving=True) is None  # e.g. a late signal
    time.sleep(0.05)
    assert not vesc.link.connected and len(wire.messages) == count


def test_the_vesc_tells_its_firmware_and_timeout(wire):
    with open_vesc(wire) as vesc:
        assert wire.wait_for(lambda w: vesc.reports.app_timeout is not None, 1.0)
    assert vesc.reports.firmware.version == "6.02" and vesc.reports.firmware.hardware == "raw"
    assert vesc.reports.app_timeout.timeout_ms == 250


@pytest.mark.parametrize(
    ("voltage", "fault", "reason"),
    [(12.0, 2, "VESC fault: under voltage"), (9.1, 0, "battery at 9.1 V, below vesc.min_voltage = 9.9 V")],
)
def test_a_fault_or_a_low_battery_in_the_vesc_report_stops_the_car(wire, voltage, fault, reason):
    wire.voltage_v, wire.fault_code = voltage, fault
    speed = SpeedSettings(duty=0.1)
    with Vesc(wire.port, SteeringSettings(), speed, values_hz=50.0, min_voltage=9.9) as vesc:
        vesc.allow_motion(vesc.stops)
        started = time.monotonic()
        while vesc.last_stop_reason != reason and time.monotonic() < started + 2:
            vesc.drive(0.0, moving=True)
            time.sleep(0.01)
        assert vesc.last_stop_reason == reason and vesc.reports.fault() == reason
        assert vesc.drive(0.0, moving=True).duty == 0.0
    assert wire.ends_stopped()


def test_the_sink_opens_no_port_and_keeps_what_would_have_been_sent(monkeypatch):
    def no_serial_port(*args, **kwargs):
        raise AssertionError("a serial port was opened")

    monkeypatch.setattr(serial, "Serial", no_serial_port)
    with Vesc(None, SteeringSettings(), SpeedSettings(duty=0.1)) as vesc:
        vesc.allow_motion(vesc.stops)
        command = vesc.drive(0.0, moving=True)
    assert command.duty == 0.1 and vesc.link.is_sink and vesc.final_stop_delivered
    opening, drive, closing = vesc.link.sent
    assert drive.startswith(bytes.fromhex("02050500002710ae1703"))  # duty 0.1, then the servo
    assert opening == closing and opening.startswith(bytes.fromhex("020505000000000000"[:14]))


def test_noise_on_the_line_does_not_end_the_reader(wire):
    """pyvesc's resync recursed once per start byte: b"\\x02" * 1000 raised RecursionError."""
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(), values_hz=20.0) as vesc:
        os.write(wire.master, b"\x02" * 3000)
        wire.voltage_v = 11.5
        time.sleep(0.1)
        vesc.request_values()
        deadline = time.monotonic() + 5
        while getattr(vesc.reports.values, "voltage_in_v", None) != 11.5 and time.monotonic() < deadline:
            vesc.request_values()
            time.sleep(0.05)
        assert vesc.reports.values is not None and vesc.reports.values.voltage_in_v == 11.5  # still reading
        assert vesc.reports.alive


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the reader re-raises
def test_a_reader_that_dies_stops_the_car_for_the_rest_of_the_run(wire, monkeypatch):
    def broken(buffer):
        raise MemoryError("a bug in decoding")

    with open_vesc(wire) as vesc:
        assert vesc.allow_motion(vesc.stops) and vesc.drive(0.0, moving=True).duty == 0.1
        monkeypatch.setattr("runtime.vesc_reader.decode", broken)
        since = time.monotonic()
        vesc.request_values()  # the reply reaches the broken reader
        vesc.reports.join(5.0)
        assert "the VESC reader failed" in vesc.last_stop_reason
        assert wire.stop_delay(since) < 2.0
        assert not vesc.allow_motion(vesc.stops) and vesc.drive(0.0, moving=True).duty == 0.0


def test_the_port_is_taken_with_tiocexcl_not_only_an_advisory_lock(wire):
    tiocgexcl = 0x80045440  # Linux: reads the tty's exclusive flag
    with open_vesc(wire):
        other = os.open(os.ttyname(wire._slave), os.O_RDWR | os.O_NOCTTY)  # root may still open it
        try:
            flag = fcntl.ioctl(other, tiocgexcl, b"\0\0\0\0")
        finally:
            os.close(other)
    assert struct.unpack("i", flag)[0] == 1


def test_no_driving_command_reaches_the_wire_before_a_live_guard_heard_that_the_car_drives(wire):
    import signal

    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), guard_stale_ms=100) as vesc:
        assert vesc.allow_motion(vesc.stops)
        assert vesc.drive(0.0, moving=True).duty == 0.0  # no "driving" heartbeat yet
        os.kill(vesc.guard.current.process.pid, signal.SIGSTOP)  # the guard cannot read it
        try:
            vesc.beat(driving=True)
            assert vesc.drive(0.0, moving=True).duty == 0.0
        finally:
            os.kill(vesc.guard.current.process.pid, signal.SIGCONT)
        assert vesc.guard.current.wait_heard_driving(2.0) and vesc.drive(0.0, moving=True).duty == 0.1
        # Read off the wire before leaving: at exit the guard discards what is still queued.
        assert wire.wait_for(lambda w: len(w.of("duty")) >= 4, 5.0)
    assert [duty for _, duty in wire.of("duty")][:3] == [0.0, 0.0, 0.0]


def test_a_guard_that_cannot_start_again_after_a_reconnect_refuses_motion_and_ends_the_run(wire, monkeypatch):
    from runtime.errors import SafetyFault
    from runtime.guard import Guard

    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), guard_stale_ms=100,
              reconnect_interval_s=0.0) as vesc:  # fmt: skip

        def no_fork(self):
            raise BlockingIOError(11, "Resource temporarily unavailable")  # fork's EAGAIN

        monkeypatch.setattr(Guard, "__enter__", no_fork)
        wire.vanish()
        wire.replug()
        for _ in range(3):  # the first write finds the old port gone, a later one reconnects
            vesc.stop("from the control thread")  # and the guard cannot start
        assert vesc.link.connected and "the guard process could not start" in vesc.guard.failure
        assert vesc.allow_motion(vesc.stops) and vesc.drive(0.0, moving=True).duty == 0.0
        with pytest.raises(SafetyFault, match="the guard process could not start"):
            vesc.beat(driving=True)


def test_a_guard_that_cannot_start_at_open_is_refused_with_one_line(wire, monkeypatch):
    from runtime.guard import Guard, GuardLost

    def dies(self):
        raise GuardLost("the guard process did not start")

    monkeypatch.setattr(Guard, "__enter__", dies)
    with pytest.raises(ActuatorError, match="could not start .*; edge-run does not drive without it"):
        Vesc(wire.port, SteeringSettings(), SpeedSettings(), guard_stale_ms=100).__enter__()
    assert wire.wait_for(lambda w: w.of("duty"), 2.0) and wire.ends_stopped()


def test_a_failing_write_tries_a_stop_before_the_port_is_let_go(wire):
    with open_vesc(wire) as vesc:
        real, stops = vesc.link.port, []

        class Unplugging:  # a drive command fails as on a cable being pulled; a stop still gets out
            def write(self, data):
                if data != vesc._stop_bytes:
                    raise OSError(5, "Input/output error")
                stops.append(data)
                return real.write(data)

            def close(self):
                real.close()

        vesc.allow_motion(vesc.stops)
        vesc.link.port = Unplugging()
        assert vesc.drive(0.0, moving=True) is None
        assert stops == [vesc._stop_bytes] and "VESC port lost" in vesc.last_stop_reason


def test_a_guard_that_is_gone_ends_the_run_at_the_next_heartbeat(wire):
    from runtime.errors import SafetyFault

    with Vesc(wire.port, SteeringSettings(), SpeedSettings(), guard_stale_ms=100) as vesc:
        vesc.guard.current.process.kill()
        vesc.guard.current.process.wait()
        with pytest.raises(SafetyFault, match="the guard process is gone; the car was stopped"):
            for _ in range(3):  # the first beats may still fit in the pipe
                vesc.beat(driving=False)
                time.sleep(0.01)


def test_what_a_dead_guard_last_heard_lets_no_command_through(wire):
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), guard_stale_ms=100) as vesc:
        assert vesc.allow_motion(vesc.stops)
        vesc.beat(driving=True)
        assert vesc.drive(0.0, moving=True).duty == 0.1  # heard: it drives
        vesc.guard.current.process.kill()
        vesc.guard.current.process.wait()
        assert vesc.guard.current.heard_driving  # what it last said stays in the shared page
        assert vesc.drive(0.0, moving=True).duty == 0.0  # but it watches nothing any more


def test_a_stopped_guard_is_noticed_and_ends_the_run(wire):
    import signal

    from runtime.errors import SafetyFault
    from runtime.guard import SILENT_S

    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1), guard_stale_ms=100) as vesc:
        assert vesc.allow_motion(vesc.stops)
        vesc.beat(driving=True)
        assert vesc.drive(0.0, moving=True).duty == 0.1
        pid = vesc.guard.current.process.pid
        os.kill(pid, signal.SIGSTOP)  # alive, its pipe with room for 65,536 beats: it would go unseen
        stopped_at = time.monotonic()
        try:
            with pytest.raises(SafetyFault, match="the guard process has not looked"):
                while time.monotonic() < stopped_at + 5:
                    vesc.beat(driving=True)
                    vesc.drive(0.0, moving=True)
                    time.sleep(0.02)
            assert time.monotonic() - stopped_at < SILENT_S + 0.5
            assert vesc.drive(0.0, moving=True).duty == 0.0
        finally:
            os.kill(pid, signal.SIGCONT)
