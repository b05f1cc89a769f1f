"""The VESC over USB serial: servo and duty/ERPM commands, always able to stop the car.

The bytes are `runtime.vesc_protocol`'s (pyvesc's encoding).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import serial

from runtime.config import SpeedSettings, SteeringSettings
from runtime.errors import ActuatorError
from runtime.vesc_protocol import encode_duty, encode_erpm, encode_servo


@dataclass(frozen=True, slots=True)
class Command:
    """What was actually written to the wire, after clamping."""

    servo: float
    duty: float = 0.0
    erpm: float = 0.0
    time_s: float = 0.0


class Vesc:
    """One serial port to the VESC, shared by the loop and the watchdog (all writes locked).

    `drive(steering_rad, moving)` maps and sends one servo + speed command and returns the
    Command sent (None while the port is down: it reconnects by itself, and the first thing
    sent after reconnecting is zero duty). `stop()` sends zero duty and neutral servo.
    As a context manager it opens the port and, on exit, stops the car before closing it.
    """

    def __init__(
        self,
        port: str,
        steering: SteeringSettings,
        speed: SpeedSettings,
        baud: int = 115200,
        clock=time.monotonic,
        reconnect_interval_s: float = 0.5,
    ):
        self.port_name, self.baud = port, baud
        self.steering, self.speed = steering, speed
        self.clock = clock
        self.reconnect_interval_s = reconnect_interval_s
        self._lock = threading.RLock()
        self._port: serial.Serial | None = None
        self._next_reconnect_s = 0.0
        self.last_command_s = 0.0  # clock time of the last fresh command (not stops)
        self.stopped = True
        self.reconnects = 0
        self._closed = False
        self._stop_bytes = encode_duty(0.0) + encode_servo(steering.neutral_servo)

    def __enter__(self) -> Vesc:
        try:
            self._port = self._open()
        except (serial.SerialException, OSError) as error:
            raise ActuatorError(
                f"VESC port {self.port_name}: cannot open ({error}); check the cable, the udev "
                "rule (/dev/sensors/vesc) and that no other program holds the port"
            ) from None
        self.stop()
        return self

    def __exit__(self, *exc) -> None:
        with self._lock:
            self.stop()
            if self._port is not None:
                try:
                    self._port.flush()
                    self._port.close()
                except (serial.SerialException, OSError):
                    pass
                self._port = None
            self._closed = True  # no reconnecting after this (e.g. a late signal handler)

    def _open(self) -> serial.Serial:
        return serial.Serial(self.port_name, self.baud, timeout=0, write_timeout=0.05)

    def drive(self, steering_rad: float, moving: bool, throttle: float = 1.0) -> Command | None:
        """Servo from the steering angle; when `moving`, duty/ERPM from the speed settings
        scaled by `throttle` in [0, 1] (a human driver's trigger; 1 for the model)."""
        servo = self.steering.servo_for(steering_rad)
        speed = self.speed
        duty = speed.duty * throttle if moving and speed.mode == "duty" else 0.0
        erpm = speed.speed_m_s * speed.erpm_per_m_s * throttle if moving and speed.mode == "erpm" else 0.0
        payload = encode_erpm(erpm) if speed.mode == "erpm" and moving else encode_duty(duty)
        with self._lock:
            if not self._write(payload + encode_servo(servo)):
                return None
            now = self.clock()
            self.last_command_s = now
            self.stopped = not moving
        return Command(servo=servo, duty=duty, erpm=erpm, time_s=now)

    def stop(self) -> bool:
        """Zero duty, neutral servo. True when the bytes reached the port."""
        with self._lock:
            self.stopped = True
            return self._write(self._stop_bytes)

    def _write(self, payload: bytes) -> bool:
        if self._closed:
            return False
        if self._port is None and not self._reconnect():
            return False
        try:
            self._port.write(payload)
            return True
        except (serial.SerialException, OSError):
            self._drop_port()
            return False

    def _drop_port(self) -> None:
        try:
            self._port.close()
        except (serial.SerialException, OSError, AttributeError):
            pass
        self._port = None
        self._next_reconnect_s = self.clock() + self.reconnect_interval_s

    def _reconnect(self) -> bool:
        if self.clock() < self._next_reconnect_s:
            return False
        try:
            port = self._open()
            port.write(self._stop_bytes)  # the first thing after reconnecting: stop
        except (serial.SerialException, OSError):
            self._next_reconnect_s = self.clock() + self.reconnect_interval_s
            return False
        self._port = port
        self.reconnects += 1
        self.stopped = True
        return True

    @property
    def connected(self) -> bool:
        return self._port is not None
