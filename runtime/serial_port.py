"""The VESC's serial port as the car needs it: taken exclusively (by the kernel, not only by an
advisory lock), retried for a moment while a previous edge-run's guard lets go of it, drained
within a bound and closed without raising. `runtime.vesc` owns what goes over it."""

from __future__ import annotations

import fcntl
import termios
import time
from collections.abc import Callable

import serial

from runtime.errors import ActuatorError

DRAIN_S = 0.2  # at close: how long the last bytes may take to leave
BUSY_RETRY_S = 1.0  # at open: a previous edge-run's guard may hold the port for a moment


def open_exclusively(name: str, baud: int, read_timeout_s: float, write_timeout_s: float) -> serial.Serial:
    port = serial.Serial(name, baud, timeout=read_timeout_s, write_timeout=write_timeout_s, exclusive=True)
    # pyserial's `exclusive` is an advisory flock, which a program that does not ask for it
    # ignores; TIOCEXCL makes the kernel refuse every other open of the tty (but root's).
    try:
        fcntl.ioctl(port.fd, termios.TIOCEXCL)
    except OSError as error:
        port.close()
        raise serial.SerialException(f"cannot take the port exclusively: {error}") from None
    return port


def open_retrying_while_busy(
    open_port: Callable[[], serial.Serial], name: str, clock=time.monotonic
) -> serial.Serial:
    """`open_port()`, retried for BUSY_RETRY_S while the port is busy; an ActuatorError that
    says what to do when it cannot be had."""
    deadline = clock() + BUSY_RETRY_S
    while True:
        try:
            return open_port()
        except (serial.SerialException, OSError) as error:
            busy = "exclusively lock" in str(error)
            if busy and clock() < deadline:
                time.sleep(0.05)
                continue
            if busy:
                raise ActuatorError(
                    f"VESC port {name} is held by another program (another edge-run, a ROS "
                    "vesc_driver, a serial console); stop it and start again"
                ) from None
            raise ActuatorError(
                f"VESC port {name}: cannot open ({error}); check the cable, the udev rule "
                "(/dev/sensors/vesc) and the dialout group"
            ) from None


def drain(port: serial.Serial) -> None:
    """Waits until the driver has sent what is queued, at most DRAIN_S (never tcdrain, which
    can wait forever on a USB link that stopped)."""
    deadline = time.monotonic() + DRAIN_S
    try:
        while port.out_waiting and time.monotonic() < deadline:
            time.sleep(0.005)
    except (serial.SerialException, OSError):
        pass


def release(port: serial.Serial, when_reads_end: Callable[[], None]) -> None:
    """Ends a read in progress (`when_reads_end` then waits for the reader), lets the last
    bytes leave within DRAIN_S and closes the port."""
    try:
        port.cancel_read()
    except (serial.SerialException, OSError):
        pass
    when_reads_end()
    drain(port)
    close_quietly(port)


def close_quietly(port: serial.Serial) -> None:
    try:
        port.close()
    except (serial.SerialException, OSError):
        pass
