"""The watchdog: a thread apart from the loop that stops the car when commands go stale."""

from __future__ import annotations

import threading
import time

from runtime.vesc import Vesc


class Watchdog:
    """Sends zero duty + neutral servo whenever no fresh command was written for `stale_ms`,
    and again every `stale_ms` while it stays stale (the loop may be hung for good).

    It only ever stops the car; it never sends a driving command. `fired` counts stale events;
    the loop disarms when it sees the count change.
    """

    def __init__(self, vesc: Vesc, stale_ms: float, clock=time.monotonic):
        self.vesc, self.stale_s, self.clock = vesc, stale_ms / 1000.0, clock
        self.fired = 0
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="watchdog", daemon=True)

    def __enter__(self) -> Watchdog:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._halt.set()
        self._thread.join(timeout=1)

    def _watch(self) -> None:
        period = self.stale_s / 5
        last_stop_s = 0.0
        while not self._halt.wait(period):
            now = self.clock()
            stale = now - self.vesc.last_command_s > self.stale_s
            if not stale:
                continue
            if not self.vesc.stopped:
                self.fired += 1
                self.vesc.stop()
                last_stop_s = now
            elif now - last_stop_s > self.stale_s:
                self.vesc.stop()
                last_stop_s = now
