"""A virtual VESC on a pseudo-terminal, for runs without a car."""

from __future__ import annotations

import os
import threading
import time

import pyvesc

from runtime.vesc import SetServoPosition


class PtyVesc:
    """The VESC's end of a pseudo-terminal: the runtime opens `port` like the real serial
    device; this side decodes every frame with pyvesc's own decoder and keeps
    (arrival time, message) in `messages`. Used by the demo, the benchmarks and the tests."""

    def __init__(self, on_message=None):
        self.on_message = on_message  # called from the reader thread with each decoded message
        self.master, slave = os.openpty()
        self.port = os.ttyname(slave)
        self._slave = slave  # kept open so the master never sees EOF between openings
        self.messages: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        buffer = b""
        while self._running:
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                time.sleep(0.005)
                continue
            now = time.monotonic()
            buffer += chunk
            while True:
                message, consumed = pyvesc.decode(buffer)
                if consumed == 0:
                    break
                buffer = buffer[consumed:]
                if message is not None:
                    with self._lock:
                        self.messages.append((now, message))
                    if self.on_message is not None:
                        self.on_message(message)

    def close(self) -> None:
        self._running = False
        os.close(self._slave)
        os.close(self.master)

    def snapshot(self) -> list[tuple[float, object]]:
        with self._lock:
            return list(self.messages)

    def of(self, kind: str) -> list[tuple[float, float]]:
        """(time, value) of every duty (as a fraction) or servo message."""
        out = []
        for when, message in self.snapshot():
            if kind == "duty" and type(message).__name__ == "SetDutyCycle":
                out.append((when, message.duty_cycle / 100_000))
            elif kind == "servo" and isinstance(message, SetServoPosition):
                out.append((when, message.servo_pos))
        return out

    def wait_for(self, predicate, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.005)
        return False

    def first_stop_after(self, since: float, neutral: float) -> float | None:
        """Time of the first zero-duty + neutral-servo pair that arrived after `since`."""
        zero_duty_at = None
        for when, message in self.snapshot():
            if when < since:
                continue
            name = type(message).__name__
            if name == "SetDutyCycle":
                zero_duty_at = when if message.duty_cycle == 0 else None
            elif isinstance(message, SetServoPosition) and zero_duty_at is not None:
                if abs(message.servo_pos - neutral) < 1e-3:
                    return zero_duty_at
        return None

    def ends_stopped(self, neutral: float) -> bool:
        duty, servo = self.of("duty"), self.of("servo")
        return bool(duty) and duty[-1][1] == 0.0 and abs(servo[-1][1] - neutral) < 1e-3
