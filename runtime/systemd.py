"""systemd's service notification protocol (sd_notify), with the standard library: READY=1
once edge-run's session is open, WATCHDOG=1 from the loop (systemd restarts a process that
stops sending it: `WatchdogSec=` in the unit). Outside systemd (no $NOTIFY_SOCKET) it does
nothing."""

from __future__ import annotations

import os
import socket
import time


class Notifier:
    def __init__(self, environ=os.environ, clock=time.monotonic):
        self.clock = clock
        address = environ.get("NOTIFY_SOCKET", "")
        self._socket = None
        if address:
            self._address = "\0" + address[1:] if address.startswith("@") else address  # abstract
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        watchdog_us = int(environ.get("WATCHDOG_USEC", "0") or 0)
        self.period_s = watchdog_us / 2e6 if watchdog_us else 0.0  # ping twice per period
        self._next_s = 0.0

    @property
    def active(self) -> bool:
        return self._socket is not None

    def send(self, state: str) -> None:
        if self._socket is not None:
            try:
                self._socket.sendto(state.encode(), self._address)
            except OSError:
                pass  # systemd gone (shutting down): nothing to tell

    def ready(self, status: str = "") -> None:
        self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def alive(self) -> None:
        """WATCHDOG=1, at most twice per watchdog period: cheap to call every step."""
        if self.period_s:
            now = self.clock()
            if now >= self._next_s:
                self._next_s = now + self.period_s
                self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._socket is not None:
            self.send("STOPPING=1")
            self._socket.close()
            self._socket = None
