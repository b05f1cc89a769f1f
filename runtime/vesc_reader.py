"""What the VESC says, read by a thread of its own from the port the Vesc holds: its values
(COMM_GET_VALUES), its firmware and its communication timeout. A fault code or a low battery in
its values is handed to `on_fault` (the Vesc stops the car), and a reader that dies to
`on_failure`: without it nobody would see a fault or a low battery. Values expire: once they
are asked for, values older than `stale_ms` are a fault of their own (the battery and the
fault code are unwatched), so the car does not drive on the last good report of a VESC that
stopped answering or a line too noisy to read."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import serial

from runtime.vesc_protocol import APPCONF_LAYOUT_SINCE, AppTimeout, Firmware, Values, decode

IDLE_S = 0.05  # while the port is down or being replaced
SAFE_TIMEOUT_MS = 250  # the longest communication timeout of a VESC that edge-run drives
TIMEOUT_ADVICE = (
    f"set App Settings → General → Timeout to {SAFE_TIMEOUT_MS} ms or less, with a brake current, in VESC "
    "Tool (docs/car.md)"
)


def timeout_problem(firmware: Firmware | None, timeout: AppTimeout | None) -> str:
    """Why the VESC's own communication timeout, the last line of defence (a hung computer, a
    lost USB link), is not confirmed safe; "" when it is (1 … SAFE_TIMEOUT_MS)."""
    if firmware is None:
        return "the VESC did not tell its firmware version, so its timeout is not confirmed"
    if timeout is None or (firmware.major, firmware.minor) < APPCONF_LAYOUT_SINCE:
        return (
            f"VESC firmware {firmware.version} did not report its communication timeout in a layout this "
            "version reads"
        )
    if not 0 < timeout.timeout_ms <= SAFE_TIMEOUT_MS:
        keeps = "forever" if timeout.timeout_ms == 0 else f"for {timeout.timeout_ms} ms"
        return f"the VESC keeps its last command {keeps} when commands stop"
    return ""


class VescReports:
    def __init__(
        self,
        port_of: Callable[[], serial.Serial | None],
        closed: Callable[[], bool],
        on_fault: Callable[[str], object],
        on_failure: Callable[[BaseException], None],
        min_voltage: float = 0.0,
        clock=time.monotonic,
        stale_ms: float = 0.0,
        safe_timeout: bool = False,
    ):
        self._port_of, self._closed = port_of, closed
        self.on_fault, self._on_failure = on_fault, on_failure
        self.min_voltage, self.clock, self.stale_ms = min_voltage, clock, stale_ms
        self.safe_timeout = safe_timeout  # driving needs the VESC's timeout confirmed safe
        self.values: Values | None = None
        self.values_s = 0.0  # clock time of the last COMM_GET_VALUES reply
        self.asked_s: float | None = None  # clock time values were first asked for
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

    def asked(self) -> None:
        """Values were asked for (COMM_GET_VALUES written): from now on they must keep coming."""
        if self.asked_s is None:
            self.asked_s = self.clock()

    @property
    def values_age_ms(self) -> float | None:
        """How old the newest values are (since they were first asked for, before the first
        reply); None before they are asked for."""
        if self.asked_s is None:
            return None
        return (self.clock() - max(self.values_s, self.asked_s)) * 1e3

    def forget_firmware(self) -> None:
        """A VESC was (re)connected: what the last one said of itself may not hold for this one."""
        self.firmware = self.app_timeout = None

    def fault(self) -> str:
        """Why the VESC's own report forbids driving (a fault code, a low battery, values too
        old to tell either, with `safe_timeout` a timeout not confirmed since it connected), or
        ""."""
        if self.safe_timeout and (problem := timeout_problem(self.firmware, self.app_timeout)):
            return problem
        age_ms = self.values_age_ms
        if self.stale_ms and age_ms is not None and age_ms > self.stale_ms:
            return (
                f"no VESC values for {age_ms:.0f} ms (vesc.values_stale_ms = {self.stale_ms:g}): its faults "
                "and the battery are unwatched"
            )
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
