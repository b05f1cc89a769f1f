"""A virtual VESC on a pseudo-terminal: the simulator's motor controller, and the far end of the
serial port in the benchmarks and the tests."""

from __future__ import annotations

import os
import threading
import time

from runtime.vesc_protocol import SetDuty, SetServo, decode


class PtyVesc:
    """The VESC's end of a pseudo-terminal. The runtime opens `port` like the real serial
    device; this side decodes every packet (`runtime.vesc_protocol`) and keeps
    (arrival time, message) in `messages`; `on_message` is called with each message from the
    reader thread. As a context manager: the pty opens and the reader starts on entry, both
    close on exit."""

    def __init__(self, on_message=None):
        self.on_message = on_message
        self.messages: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        self._running = False
        self.port = ""

    def __enter__(self) -> PtyVesc:
        self.master, self._slave = os.openpty()  # the slave stays open: no EOF between openings
        self.port = os.ttyname(self._slave)
        self._running = True
        self._thread = threading.Thread(target=self._read, name="pty-vesc", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._running = False
        os.close(self._slave)
        os.close(self.master)

    def _read(self) -> None:
        buffer = b""
        while self._running:
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                time.sleep(0.005)
                continue
            now = time.monotonic()
            messages, used = decode(buffer + chunk)
            buffer = (buffer + chunk)[used:]
            for message in messages:
                with self._lock:
                    self.messages.append((now, message))
                if self.on_message is not None:
                    self.on_message(message)

    def snapshot(self) -> list[tuple[float, object]]:
        with self._lock:
            return list(self.messages)

    def of(self, kind: str) -> list[tuple[float, float]]:
        """(time, value) of every duty (a fraction) or servo message."""
        if kind == "duty":
            return [(when, m.duty) for when, m in self.snapshot() if isinstance(m, SetDuty)]
        return [(when, m.position) for when, m in self.snapshot() if isinstance(m, SetServo)]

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
            if isinstance(message, SetDuty):
                zero_duty_at = when if message.duty == 0 else None
            elif isinstance(message, SetServo) and zero_duty_at is not None:
                if abs(message.position - neutral) < 1e-3:
                    return zero_duty_at
        return None

    def ends_stopped(self, neutral: float) -> bool:
        duty, servo = self.of("duty"), self.of("servo")
        return bool(duty) and duty[-1][1] == 0.0 and abs(servo[-1][1] - neutral) < 1e-3
