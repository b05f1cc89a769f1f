"""What the VESC says, read by a thread of its own from the port the Vesc holds: its values
(COMM_GET_VALUES), its firmware and its communication timeout. A fault code or a low battery in
its values is handed to `on_fault` (the Vesc stops the car), and a reader that dies to
`on_failure`: without it nobody would see a fault or a low battery."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import serial

from runtime.vesc_protocol import AppTimeout, Firmware, Values, decode

IDLE_S = 0.05  # while the port is down or being replaced


class VescReports:
    def __init__(
        self,
        port_of: Callable[[], serial.Serial | None],
        closed: Callable[[], bool],
        on_fault: Callable[[str], object],
        on_failure: Callable[[BaseException], None],
        min_voltage: float = 0.0,
        clock=time.monotonic,
    ):
        self._port_of, self._closed = port_of, closed
        self.on_fault, self._on_failure = on_fault, on_failure
        self.min_voltage, self.clock = min_voltage, clock
        self.values: Values | None = None
        self.values_s = 0.0  # clock time of the last COMM_GET_VALUES reply
        self.firmware: Firmware | None = None
        self.app_timeout: AppTimeout | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._read, name="vesc-reader", daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout_s: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def fault(self) -> str:
        """Why the VESC's own report forbids driving (a fault code, a low battery), or ""."""
        values = self.values
        if values is None:
            return ""
        if values.fault_code:
            return f"VESC fault: {values.fault}"
        if self.min_voltage and values.voltage_in_v < self.min_voltage:
            return f"battery at {values.voltage_in_v:.1f} V, below vesc.min_voltage = {self.min_voltage} V"
        return ""

    def _read(self) -> None:
        try:
            self._read_replies()
        except BaseException as error:  # noqa: BLE001 - whatever it was, the car must not drive on
            self._on_failure(error)
            raise

    def _read_replies(self) -> None:
        buffer = b""
        while not self._closed():
            port = self._port_of()
            if port is None:
                time.sleep(IDLE_S)
                continue
            try:  # pyserial's own read (up to its timeout); cancel_read() ends it at once
                buffer += port.read(max(port.in_waiting, 1))
            except (serial.SerialException, OSError, ValueError, TypeError, AttributeError):
                time.sleep(IDLE_S)  # the port is being replaced or closed: the writer handles it
                continue
            messages, used = decode(buffer)
            buffer = buffer[used:]
            for message in messages:
                self._on_reply(message)

    def _on_reply(self, message) -> None:
        if isinstance(message, Values):
            self.values, self.values_s = message, self.clock()
            reason = self.fault()
            if reason:
                self.on_fault(reason)
        elif isinstance(message, Firmware):
            self.firmware = message
        elif isinstance(message, AppTimeout):
            self.app_timeout = message
