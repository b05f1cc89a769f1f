"""The guard process as the Vesc keeps it: one for every port the Vesc opens, asked before each
driving command whether it has heard that the car drives, heeded when it stopped the car, and
beaten by the loop. `runtime.guard` is the process itself."""

from __future__ import annotations

from collections.abc import Callable

from runtime.errors import SafetyFault
from runtime.guard import SILENT_S, Guard, GuardLost

GUARD_ACK_S = 0.005  # how long a first driving command waits for the guard to have read "driving"


class PortGuard:
    """`stale_ms` None: no guard is wanted (the sink, the simulator without one). A guard that
    cannot start (fork's EAGAIN, a guard that dies at once) leaves `failure` set and latches a
    stop through `latch`: no driving command is written then, and the loop's next heartbeat ends
    the run (SafetyFault), whichever thread reconnected."""

    def __init__(self, stale_ms: float | None, latch: Callable[[str], None]):
        self.stale_ms, self._latch = stale_ms, latch
        self.current: Guard | None = None
        self.failure = ""  # why the guard could not start, while it could not
        self._fired_seen = 0

    def start(self, fd: int, stop: bytes) -> None:
        """The guard for the port just opened (its descriptor `fd`; `stop`: the stop bytes)."""
        if self.stale_ms is None:
            return
        try:
            self.current = Guard(fd, stop, self.stale_ms).__enter__()
        except (GuardLost, OSError) as error:
            self.current = None
            self.failure = f"the guard process could not start ({error})"
            self._latch(self.failure)
            return
        self.failure = ""
        self._fired_seen = self.current.fired

    def stop(self) -> None:
        guard, self.current = self.current, None
        if guard is not None:
            guard.__exit__()

    def watches(self) -> bool:
        """A driving command may go out: no guard is wanted here, or a live, responsive one has
        read that the car drives (`beat(True)` before the command; it answers within
        GUARD_ACK_S). What a dead guard last acknowledged counts for nothing."""
        if self.stale_ms is None:
            return True
        guard = self.current
        return guard is not None and guard.responsive and guard.wait_heard_driving(GUARD_ACK_S)

    def heed(self) -> bool:
        """Latches the stop when the guard process stopped the car since we last looked."""
        if self.current is None or self.current.fired == self._fired_seen:
            return False
        self._fired_seen = self.current.fired
        self._latch("the guard stopped the car: edge-run was frozen")
        return True

    def beat(self, driving: bool) -> None:
        """The heartbeat: before a driving command (`driving`) and after each step. Raises
        SafetyFault when the guard is gone or could not start again."""
        if self.failure:
            raise SafetyFault(f"{self.failure}; the car was stopped")
        guard = self.current
        if guard is None:
            return
        try:
            guard.beat(driving)
        except GuardLost as error:  # the loop's way out stops the car
            raise SafetyFault(f"{error}; the car was stopped") from None
        if not guard.responsive:
            raise SafetyFault(f"the guard process has not looked for {SILENT_S:g} s (stopped or frozen); "
                              "the car was stopped")  # fmt: skip
