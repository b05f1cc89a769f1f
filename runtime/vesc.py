"""The VESC over USB serial: servo and duty/ERPM commands, always able to stop the car.

The bytes are `runtime.vesc_protocol`'s (pyvesc's encoding). Every write goes through one lock,
shared by the loop, the watchdog, the reader, the control channel and the signal handlers.

`Vesc` holds one serial port to the VESC; `port=None` is a sink that keeps the bytes that would
have been sent (`link.sent`), for runs whose frames are not the scene in front of the car.
`drive(steering_rad, moving)` maps and sends one servo + speed command and returns the Command
sent (None while the port is down: `runtime.vesc_link` reconnects by itself, and the first thing
sent after reconnecting is a stop). `stop(reason)` sends the stop and latches it. Entering opens
the port exclusively (`runtime.serial_port`), starts the reader (`runtime.vesc_reader`: a fault
code or a low voltage stops the car) and, with `guard_stale_ms`, the guard process
(`runtime.vesc_guard`); then it asks the firmware version and communication timeout and stops
the car. Leaving stops the car, lets the last bytes leave within a bound and closes the port;
`final_stop_delivered` says whether that stop reached the port.

Stops latch: after any stop (the loop's, the watchdog's, a signal's, a reconnect, a write
timeout, a VESC fault, the guard, a person's STOP) no command moves the car until the loop
allows motion again, which it does only when a person arms it. `stops` counts them and
`last_stop_reason` says why, so the loop can tell a stop behind its back.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from runtime.config import SpeedSettings, SteeringSettings
from runtime.errors import ActuatorError, ConfigError
from runtime.serial_port import open_retrying_while_busy, release
from runtime.vesc_guard import PortGuard
from runtime.vesc_link import VescLink
from runtime.vesc_protocol import (
    FW_VERSION,
    GET_APPCONF,
    GET_VALUES,
    encode_brake,
    encode_duty,
    encode_erpm,
    encode_request,
    encode_servo,
)
from runtime.vesc_reader import TIMEOUT_ADVICE, VescReports, timeout_problem

REQUEST_VALUES = encode_request(GET_VALUES)
ASK_WHO = encode_request(FW_VERSION) + encode_request(GET_APPCONF)  # its firmware and its timeout
ZERO_DUTY = encode_duty(0.0)  # sent with the servo on every step the car may not move
SINK = "no VESC: commands recorded, not sent"
FIRMWARE_WAIT_S = 0.5  # how long the VESC may take to tell its firmware and timeout


@dataclass(frozen=True, slots=True)
class Command:
    """What was actually written to the wire, after clamping."""

    servo: float
    duty: float = 0.0
    erpm: float = 0.0
    time_s: float = 0.0


def stop_bytes(steering: SteeringSettings, speed: SpeedSettings) -> bytes:
    """Zero duty and the neutral servo; with `speed.stop = "brake"`, a brake current after."""
    stop = ZERO_DUTY + encode_servo(steering.neutral_servo)
    return stop + encode_brake(speed.brake_current_a) if speed.stop == "brake" else stop


class Vesc:
    """The VESC on one serial port, or the sink (see the module's description)."""

    def __init__(
        self,
        port: str | None,
        steering: SteeringSettings,
        speed: SpeedSettings,
        baud: int = 115200,
        clock=time.monotonic,
        reconnect_interval_s: float = 0.5,
        guard_stale_ms: float | None = None,
        values_hz: float = 0.0,
        min_voltage: float = 0.0,
        values_stale_ms: float = 0.0,
        safe_timeout: bool = False,
    ):
        self.port_name, self.steering, self.speed, self.clock = port, steering, speed, clock
        self.values_period_s = 1.0 / values_hz if values_hz else 0.0
        self._lock = threading.RLock()
        self._stop_bytes = stop_bytes(steering, speed)
        self.guard = PortGuard(guard_stale_ms, self._latch)
        self.link = VescLink(port, baud, self._stop_bytes, self._latch, self.guard, clock,
                             reconnect_interval_s, on_reconnect=self._reconnected)  # fmt: skip
        self.reports = VescReports(lambda: self.link.port, lambda: self.link.closed, self.stop,
                                   self._reader_failed, min_voltage, clock, values_stale_ms,
                                   safe_timeout)  # fmt: skip
        self._next_values_s = 0.0
        self._may_move = False
        self._refused = False  # for good: the run is ending (a signal)
        self.last_command_s = 0.0  # clock time of the last fresh command (not stops)
        self.stops = 0
        self.last_stop_reason = ""
        self.final_stop_delivered = False

    @property
    def description(self) -> str:
        return SINK if self.link.is_sink else f"VESC {self.port_name}"

    # lifecycle

    def __enter__(self) -> Vesc:
        link = self.link
        if not link.is_sink:
            with self._lock:
                link.port = open_retrying_while_busy(link.open, self.port_name, self.clock)
                self.guard.start(link.port.fd, self._stop_bytes)
                if self.guard.failure:
                    link.port.write(self._stop_bytes)
                    link.port.close()
                    link.port = None
                    raise ActuatorError(f"{self.guard.failure}; edge-run does not drive without it")
            self.reports.start()
            link.write(ASK_WHO)
        self.stop("start")
        return self

    def __exit__(self, *exc) -> None:
        with self._lock:
            self.final_stop_delivered = self.stop("exit")
            self.link.closed = True  # no reconnecting after this (e.g. a late signal handler)
            port, self.link.port = self.link.port, None
        if port is not None:  # outside the lock: a close may wait for the driver
            release(port, lambda: self.reports.join(1.0))
        self.guard.stop()

    # commands

    def drive(self, steering_rad: float, moving: bool, throttle: float = 1.0) -> Command | None:
        """Servo from the steering angle; when `moving` and motion is allowed, duty/ERPM from
        the speed settings scaled by `throttle` in [0, 1] (a human driver's trigger; 1 for the
        model). Also asks the VESC for its values now and then."""
        return self.send(self.steering.servo_for(steering_rad), *self.speed.command(throttle), moving)

    def send(
        self, servo: float, duty: float = 0.0, erpm: float = 0.0, moving: bool = False
    ) -> Command | None:
        """A servo position (0 … 1, as it is) and, when `moving` and motion is allowed, the duty
        (or, when given, the ERPM); zero duty otherwise. The Command sent, or None while the
        port is down. For calibration, which sets positions before there is a mapping."""
        with self._lock:
            now = self.clock()
            tail = encode_servo(servo)
            if self.values_period_s and now >= self._next_values_s:
                tail += REQUEST_VALUES
                self._next_values_s = now + self.values_period_s
                self.reports.asked()
            # A driving command is encoded before the last checks, so that as little as can be
            # lies between them and the write: a process frozen there (SIGSTOP, a stalled VM)
            # wakes up to send what it had decided before the guard stopped the car.
            drive = ((encode_erpm(erpm) if erpm else encode_duty(duty)) + tail) if moving else b""
            self.guard.heed()
            moving = moving and self._may_move and not self._refused and self.guard.watches()
            duty, erpm = (duty, erpm) if moving else (0.0, 0.0)
            if not self.link.write(drive if moving else ZERO_DUTY + tail):
                return None
            stopped = not moving
            if moving and self.guard.heed():  # it fired while the command was on its way out
                stopped, duty, erpm = self.link.write(self._stop_bytes, force=True), 0.0, 0.0
            self.last_command_s = now
            self.link.stopped = stopped  # the last bytes that reached the port were a stop
        return Command(servo=servo, duty=duty, erpm=erpm, time_s=now)

    def stop(self, reason: str = "stop") -> bool:
        """The stop bytes, now; latched: nothing moves the car until `allow_motion`. True when
        the bytes reached the port (or the sink). Never refused, not even while reconnecting."""
        with self._lock:
            self._latch(reason)
            delivered = self.link.write(self._stop_bytes, force=True)
            if delivered:
                self.link.stopped = True
            return delivered

    def request_values(self) -> bool:
        """Asks the VESC for COMM_GET_VALUES now (the reply lands in `values`); moves nothing."""
        with self._lock:
            self.reports.asked()
            return self.link.write(REQUEST_VALUES)

    def repeat_stop(self) -> bool:
        """The stop bytes again, for a car already stopped (not a new stop: nothing latches)."""
        with self._lock:
            delivered = self.link.write(self._stop_bytes, force=True)
            self.link.stopped = self.link.stopped or delivered
            return delivered

    def _latch(self, reason: str) -> None:
        self._may_move = False
        self.stops += 1
        self.last_stop_reason = reason

    def allow_motion(self, stops_seen: int) -> bool:
        """Lets drive() move the car again, unless a stop came after `stops_seen` (then the
        caller has not seen it yet, and must not move)."""
        with self._lock:
            if self.stops != stops_seen or self.link.closed or self._refused:
                return False
            self._may_move = True
            return True

    def refuse_motion(self) -> None:
        """No command moves the car from now on. Safe in a signal handler, which may run in
        the middle of a write on the same thread: it takes no lock and writes nothing."""
        self._refused = True

    @property
    def may_move(self) -> bool:
        return self._may_move and not self._refused

    def beat(self, driving: bool) -> None:
        """The guard's heartbeat (PortGuard.beat): raises SafetyFault when it is gone."""
        self.guard.beat(driving)

    def _reconnected(self, port) -> None:
        """The port came back: it may be another VESC (swapped, reflashed), so it is asked again
        who it is and what its timeout is; with `safe_timeout`, the car may not move until it
        has answered a safe one (`VescReports.fault`)."""
        self.reports.forget_firmware()
        port.write(ASK_WHO)

    def _reader_failed(self, error: BaseException) -> None:
        """Should the reader fail, the car stops for the rest of the run: without it nobody
        sees a VESC fault or a low battery."""
        self.refuse_motion()
        self.stop(f"the VESC reader failed ({error!r:.80}); faults and the battery were unwatched")


def check_vesc_timeout(vesc: Vesc, say, warn, beyond_caps: str = "") -> None:
    """The VESC's own communication timeout is the last line of defence (a hung computer, a
    lost USB link): say what it is; when it cannot be confirmed, is 0 (never) or long, refuse
    the car (ConfigError), or only warn where `beyond_caps` (safety.beyond_caps.vesc_timeout)
    says why. (After a reconnect the Vesc checks it again itself: `VescReports.fault`.)"""
    deadline = time.monotonic() + FIRMWARE_WAIT_S
    while (vesc.reports.firmware is None or vesc.reports.app_timeout is None) and time.monotonic() < deadline:
        time.sleep(0.01)
    firmware, timeout = vesc.reports.firmware, vesc.reports.app_timeout
    problem = timeout_problem(firmware, timeout)
    if problem and not beyond_caps:
        raise ConfigError(f"{problem}; edge-run does not drive this car: {TIMEOUT_ADVICE}")
    if problem:
        warn(f"edge-run: WARNING: {problem} (safety.beyond_caps.vesc_timeout: {beyond_caps}): "
             + TIMEOUT_ADVICE)  # fmt: skip
        return
    say(
        f"edge-run: VESC firmware {firmware.version} {firmware.hardware}, communication timeout "
        f"{timeout.timeout_ms} ms, brake {timeout.brake_current_a:g} A"
    )
