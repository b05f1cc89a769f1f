"""The serial port as the Vesc writes to it, always under the Vesc's lock.

It reconnects by itself, at most every `reconnect_interval_s` unless a stop forces it; the first
bytes after reconnecting are a stop (latched), the guard is started again for the new port and
`on_reconnect` is told (the Vesc asks the VESC again who it is).
A write that times out throws away what is queued (older commands only) and puts the stop in
front; a lost port gets a stop tried before it is let go. `port=None` is the sink: the bytes are
kept in `sent`.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

import serial

from runtime.serial_port import close_quietly, open_exclusively
from runtime.vesc_guard import PortGuard

WRITE_TIMEOUT_S = 0.05  # a write blocked this long raises: the watchdog's stop is never held longer
READ_TIMEOUT_S = 0.1  # the reader thread's wait for the VESC's replies


class VescLink:
    def __init__(
        self,
        name: str | None,
        baud: int,
        stop: bytes,
        latch: Callable[[str], None],
        guard: PortGuard,
        clock=time.monotonic,
        reconnect_interval_s: float = 0.5,
        on_reconnect: Callable[[serial.Serial], None] = lambda port: None,
    ):
        self.name, self.baud, self.stop_bytes = name, baud, stop
        self.on_reconnect = on_reconnect
        self._latch, self.guard, self.clock = latch, guard, clock
        self.reconnect_interval_s = reconnect_interval_s
        self.port: serial.Serial | None = None
        self.closed = False  # for good: no reconnecting (e.g. a late signal handler)
        self.stopped = False  # the last bytes that reached the port were a stop
        self.sent: collections.deque[bytes] = collections.deque(maxlen=4096)  # the sink's bytes
        self._next_reconnect_s = 0.0

    @property
    def is_sink(self) -> bool:
        return self.name is None

    @property
    def connected(self) -> bool:
        return self.is_sink or self.port is not None

    def open(self) -> serial.Serial:
        return open_exclusively(self.name, self.baud, READ_TIMEOUT_S, WRITE_TIMEOUT_S)

    def write(self, payload: bytes, force: bool = False) -> bool:
        """`payload` onto the wire (or into the sink); False when it did not get there. `force`:
        reconnect now if the port is down, whatever the lockout (stops do)."""
        if self.closed:
            return False
        if self.is_sink:
            self.sent.append(payload)
            return True
        if self.port is None and not self._reconnect(force):
            return False
        try:
            self.port.write(payload)
            return True
        except serial.SerialTimeoutException:
            # The link does not drain (a USB stall, a VESC that stopped reading): throw away
            # what is queued, which can only be older commands, and put the stop in front.
            self._latch("VESC port: a write timed out; queued commands were discarded")
            try:
                self.port.reset_output_buffer()
                self.port.write(self.stop_bytes)
            except (serial.SerialException, OSError):
                return False
            self.stopped = True
            return payload == self.stop_bytes  # a stop got through; a drive command did not
        except (serial.SerialException, OSError) as error:
            self._latch(f"VESC port lost ({error})")
            try:
                self.port.write(self.stop_bytes)  # try a stop before letting the port go
            except (serial.SerialException, OSError):
                pass
            self._drop()
            return False

    def _drop(self) -> None:
        port, self.port = self.port, None
        close_quietly(port)
        self.guard.stop()
        self._next_reconnect_s = self.clock() + self.reconnect_interval_s

    def _reconnect(self, force: bool) -> bool:
        if not force and self.clock() < self._next_reconnect_s:
            return False
        try:
            port = self.open()
            port.write(self.stop_bytes)  # the first thing after reconnecting: stop
        except (serial.SerialException, OSError):
            self._next_reconnect_s = self.clock() + self.reconnect_interval_s
            return False
        self.port = port
        self._latch("VESC port reconnected")
        self.stopped = True
        self.guard.start(port.fd, self.stop_bytes)
        try:
            self.on_reconnect(port)
        except (serial.SerialException, OSError):
            pass  # the next write finds the port gone
        return True
