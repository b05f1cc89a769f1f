"""The guard process on its own: it stops the car when edge-run's pipe ends or its heartbeat
goes stale while driving, and never otherwise."""

from __future__ import annotations

import os
import time

import pytest

from runtime.guard import Guard, GuardLost
from runtime.vesc_protocol import encode_duty, encode_servo
from tests.support import NEUTRAL, STOP_WITHIN_S

STOP = encode_duty(0.0) + encode_servo(NEUTRAL)
DRIVE = encode_duty(0.1) + encode_servo(0.4)


@pytest.fixture
def port(wire):
    fd = os.open(wire.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    yield fd
    os.close(fd)


def test_the_end_of_its_pipe_sends_the_stop(wire, port):
    guard = Guard(port, STOP, stale_ms=100).__enter__()
    os.write(port, DRIVE)
    assert wire.wait_for(lambda w: w.moving(), 2.0)
    ended_at = time.monotonic()
    guard.__exit__()  # as when edge-run dies: the kernel closes its end of the pipe
    assert wire.stop_delay(ended_at) <= STOP_WITHIN_S
    assert not guard.alive


def test_a_stale_heartbeat_while_driving_stops_the_car_and_is_counted(wire, port):
    with Guard(port, STOP, stale_ms=100) as guard:
        for _ in range(5):
            guard.beat(driving=True)
            os.write(port, DRIVE)
            time.sleep(0.03)
        last_beat = time.monotonic()
        assert wire.stop_delay(last_beat) <= STOP_WITHIN_S  # stale_ms 100, then a poll of 25 ms
        assert wire.wait_for(lambda w: guard.fired == 1, 1.0)
        guard.beat(driving=False)  # the loop is back and knows it is stopped
        time.sleep(0.3)
        assert guard.fired == 1


def test_silence_while_stopped_is_no_reason_to_act(wire, port):
    with Guard(port, STOP, stale_ms=50) as guard:
        guard.beat(driving=False)
        time.sleep(0.3)
        assert guard.fired == 0
    assert len(wire.of("duty")) == 1  # only the stop at its end


def test_a_guard_that_is_gone_is_noticed_at_the_next_beat(port):
    with Guard(port, STOP, stale_ms=100) as guard:
        guard.process.kill()
        guard.process.wait()
        assert not guard.alive
        with pytest.raises(GuardLost, match="the guard process is gone"):
            for _ in range(3):  # the first write may still fit in the pipe's buffer
                guard.beat(driving=True)
                time.sleep(0.01)


def test_the_guard_acknowledges_driving_beats_and_forgets_them_when_idle(port):
    with Guard(port, STOP, stale_ms=100) as guard:
        assert not guard.heard_driving
        guard.beat(driving=True)
        assert guard.wait_heard_driving(1.0)
        guard.beat(driving=False)
        deadline = time.monotonic() + 1.0
        while guard.heard_driving and time.monotonic() < deadline:
            time.sleep(0.001)
        assert not guard.heard_driving


def test_the_guard_counts_its_stop_before_it_writes_it(monkeypatch):
    """edge-run reads the count after each write: counted first, a command that crossed the
    stop is followed by another at once, however long the stop takes to get out."""
    import mmap
    import struct
    import threading

    from runtime.guard import SHARED_SIZE, _guard

    serial_read, serial_write = os.pipe()
    os.set_blocking(serial_write, False)
    try:
        while True:
            os.write(serial_write, b"x" * 4096)  # full: the stop waits (up to 0.5 s) to get out
    except BlockingIOError:
        pass
    beats_read, beats_write = os.pipe()
    shared = mmap.mmap(-1, SHARED_SIZE)
    monkeypatch.setattr("runtime.guard.signal.signal", lambda *args: None)  # a thread here, not a process
    arguments = (serial_write, beats_read, shared, 0.05, STOP)
    watcher = threading.Thread(target=_guard, args=arguments, daemon=True)
    watcher.start()
    os.write(beats_write, b"D")  # driving, then silence: frozen
    deadline = time.monotonic() + 2.0
    while struct.unpack_from("<I", shared, 0)[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.001)
    counted_at = time.monotonic()
    assert struct.unpack_from("<I", shared, 0)[0] == 1
    assert not struct.unpack_from("<I", shared, 8)[0]  # no longer watching a moving car
    os.close(beats_write)  # end of file: the guard's last stop, then it returns
    watcher.join(timeout=3.0)
    assert time.monotonic() - counted_at > 0.3  # it was counted while the stop still waited
    for fd in (serial_read, serial_write, beats_read):
        os.close(fd)


def test_a_guard_whose_edge_run_stays_frozen_says_the_stop_again(wire, port):
    with Guard(port, STOP, stale_ms=50) as guard:
        guard.beat(driving=True)
        os.write(port, DRIVE)
        frozen_at = time.monotonic()
        time.sleep(0.6)
        stops = [when for when, duty in wire.of("duty") if duty == 0 and when > frozen_at]
        assert guard.fired == 1 and len(stops) >= 3  # counted once, said again while it lasts


def test_the_guards_stop_overtakes_commands_still_queued_for_the_vesc(monkeypatch):
    """What edge-run queued before it froze is thrown away first (TCOFLUSH), so the stop is the
    next thing a VESC that reads again gets. (A pseudo-terminal hands bytes over at once, so
    the flush is shown by when it happens, in the guard's own code run in this process.)"""
    import mmap
    import select
    import termios
    import threading

    from runtime.guard import SHARED_SIZE, _guard

    serial_read, serial_write = os.pipe()
    beats_read, beats_write = os.pipe()
    flushes = []

    def flush(fd, queue):
        flushes.append((fd, queue, bool(select.select([serial_read], [], [], 0)[0])))

    monkeypatch.setattr("runtime.guard.termios.tcflush", flush)
    monkeypatch.setattr("runtime.guard.signal.signal", lambda *args: None)  # a thread here, not a process
    arguments = (serial_write, beats_read, mmap.mmap(-1, SHARED_SIZE), 0.05, STOP)
    watcher = threading.Thread(target=_guard, args=arguments, daemon=True)
    watcher.start()
    os.write(beats_write, b"I")
    os.close(beats_write)  # edge-run is gone: the guard's stop
    watcher.join(timeout=3.0)
    assert flushes == [(serial_write, termios.TCOFLUSH, False)]  # before a byte of the stop
    assert os.read(serial_read, 100) == STOP
    for fd in (serial_read, serial_write, beats_read):
        os.close(fd)
