"""The watchdog: a thread apart from the loop that stops the car when commands go stale."""

from __future__ import annotations

import threading
import time

from runtime.vesc import Vesc


class Watchdog:
    """Sends the stop whenever no fresh command was written for `stale_ms`, and again every
    `stale_ms` while it stays stale (the loop may be hung for good).

    It only ever stops the car; it never sends a driving command. `fired` counts stale events.
    It cannot die silently: if its thread fails, or ends while the watchdog is still needed,
    it stops the car and calls `on_failure(reason)`; the loop checks `alive` every step. It
    watches the loop's thread too, and stops the car when that thread is gone.
    """

    def __init__(self, vesc: Vesc, stale_ms: float, on_failure=None, clock=time.monotonic):
        self.vesc, self.stale_s, self.clock = vesc, stale_ms / 1000.0, clock
        self.on_failure = on_failure or (lambda reason: None)
        self.fired = 0
        self.failure = ""
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)

    def __enter__(self) -> Watchdog:
        self._loop_thread = threading.current_thread()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._halt.set()
        self._thread.join(timeout=1)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and not self.failure

    def _run(self) -> None:
        try:
            ended = self._watch()
        except BaseException as error:  # noqa: BLE001 - whatever it was, the car must stop
            ended = f"the watchdog failed: {type(error).__name__}: {error}"
        if not self._halt.is_set():
            self._fail(ended or "the watchdog stopped watching")

    def _fail(self, reason: str) -> None:
        self.failure = reason
        self.vesc.stop(reason)
        self.on_failure(reason)

    def _watch(self) -> str | None:
        """Until halted; or the reason it cannot go on."""
        period = self.stale_s / 5
        last_stop_s = 0.0
        while not self._halt.wait(period):
            if not self._loop_thread.is_alive():
                return "the loop's thread is gone"
            now = self.clock()
            if now - self.vesc.last_command_s <= self.stale_s:
                continue
            if self.vesc.may_move or not self.vesc.link.stopped:
                self.fired += 1
                self.vesc.stop(f"watchdog: no command for {self.stale_s * 1000:.0f} ms")
                last_stop_s = now
            elif now - last_stop_s > self.stale_s:  # stopped and silent: say it again, in case
                self.vesc.repeat_stop()
                last_stop_s = now
        return None
