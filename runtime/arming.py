"""Who allows the car to move, and why it does not.

The car moves only while armed, and it arms only
- when a person asks (`request`, from the control channel `edge-run arm` or the dashboard),
- while a person holds the gamepad's dead-man button, pressed again after every stop,
- by itself, with `safety.require_arm = false` (the simulator and the benchmarks only),
and only when the run is ready: more than `arm_frames` valid steps since the start or the last
stop (the model's state is fresh) and no fault standing (a VESC fault, a low battery). Every
stop the loop learns of (a stall, the watchdog, a reconnect, a write timeout, the guard, a
signal, a person's STOP, the dead-man let go) disarms, and the car then stays stopped until a
person arms it again; a person's STOP is never undone by the car itself.

A person's request arms for a lease (`lease_ms`): whoever asked must renew it (`renew`, with the
lease they were given) or the car disarms when it lapses, as the F1TENTH mux drops an input
after 0.2 s of silence. A phone that loses Wi-Fi, a laptop that sleeps, an `edge-run arm` whose
shell was closed: silence is a stop. (The dead-man button is not a lease: the gamepad's own
`teleop.stale_ms` watches it.)
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple


class Answer(NamedTuple):
    """What a request to arm got: whether it armed, what to tell the person, and the lease to
    renew ("" when it did not arm, or when arming holds no lease)."""

    accepted: bool
    message: str
    lease: str = ""


@dataclass
class _Request:
    who: str
    answered: threading.Event
    accepted: bool = False
    message: str = ""
    lease: str = ""


class Arming:
    """`update()` once per loop step (the loop's thread) says whether the car may move;
    `request()` and `person_stopped()` come from other threads (the control channel).
    `status` says, for people, whether it is armed and what to do if not."""

    @classmethod
    def of(cls, safety, deadman: bool = False) -> Arming:
        """The arming rule of the car's `safety` settings (a dead-man where a gamepad is)."""
        lease_ms = safety.arm_lease_ms if safety.require_arm else 0
        return cls(safety.require_arm, safety.arm_frames, deadman=deadman, lease_ms=lease_ms)

    def __init__(
        self,
        require_person: bool,
        warmup_steps: int,
        deadman: bool = False,
        lease_ms: float = 0.0,
        clock=time.monotonic,
    ):
        self.require_person, self.warmup_steps, self.deadman = require_person, warmup_steps, deadman
        self.lease_ms, self.clock = lease_ms, clock
        self.armed = False
        self.by = ""
        self.reason = "not armed yet"  # why the car is not armed (while it is not)
        self._warm = 0
        self._held = False
        self._need_release = True  # a dead-man held since before the start does not arm
        self._latched_by_person = False
        self._request: _Request | None = None
        self._lease = ""  # the lease the car is armed on ("" when none)
        self._renewed_s = 0.0
        self._lock = threading.Lock()

    @property
    def status(self) -> str:
        if self.armed:
            return f"armed by {self.by}"
        if self.deadman:
            todo = (
                "release the dead-man button and press it again"
                if self._need_release and self._held
                else ("press and hold the dead-man button")
            )
        elif self.require_person:
            todo = "arm with edge-run arm (or the dashboard)"
        elif self._latched_by_person:
            todo = "a person stopped it: arm with edge-run arm"
        else:
            todo = "it arms itself when ready"
        return f"disarmed: {self.reason}; {todo}"

    def request(self, who: str, timeout_s: float = 1.0) -> Answer:
        """A person asks to arm; the loop decides at its next step. With `lease_ms`, the answer
        holds the lease to renew while the person wants the car armed."""
        if self.deadman:
            return Answer(False, "not armed: this car arms by its gamepad's dead-man button")
        request = _Request(who, threading.Event())
        with self._lock:
            if self.armed:
                return self._already()
            self._request = request
        if not request.answered.wait(timeout_s):
            with self._lock:
                if self._request is request:
                    self._request = None
                elif request.answered.is_set():  # the loop took it just as the wait ended
                    return Answer(request.accepted, request.message, request.lease)
            return Answer(False, f"not armed: the loop did not answer within {timeout_s:g} s")
        return Answer(request.accepted, request.message, request.lease)

    def renew(self, lease: str) -> bool:
        """The lease's holder is still there; False when the car is no longer armed on it."""
        with self._lock:
            if not lease or not self.armed or lease != self._lease:
                return False
            self._renewed_s = self.clock()
            return True

    def release(self, lease: str, reason: str) -> None:
        """The lease's holder is gone (its connection closed): disarmed now, for `reason`."""
        with self._lock:
            if lease and self.armed and lease == self._lease:
                self._disarm(reason)

    def person_stopped(self, reason: str) -> None:
        """A person's STOP: disarmed now, and the car does not arm itself until a person arms
        it again."""
        with self._lock:
            self._disarm(reason)
            self._latched_by_person = True

    def update(
        self,
        valid_step: bool,
        stop_reason: str,
        deadman_held: bool | None,
        fault: str,
        released: bool = False,
    ) -> bool:
        """One loop step: `valid_step` (a fresh frame went through the model), `stop_reason` of
        a stop since the last step ("" when none), the dead-man button (held, released, or None:
        not known, as from a gamepad that went silent; `released`: it was up at some moment
        since the last step, even if held again), `fault` ("" when the VESC allows driving).
        Returns whether the car may move."""
        with self._lock:
            if stop_reason:
                self._disarm(stop_reason)
                self._warm = 0
                self._need_release = True
            self._warm = self._warm + 1 if valid_step else 0
            not_ready = fault or ("" if self._warm > self.warmup_steps else "warming up (fresh model state)")
            if self.deadman:
                self._held = bool(deadman_held)
                if deadman_held is False or (released and deadman_held is not None):
                    self._need_release = False  # seen released: the next press arms
                if not self._held and self.armed:
                    self._disarm("dead-man button released")
            if self.armed and not_ready:
                self._disarm(not_ready)
            if self.armed and self._lease:
                silent_ms = (self.clock() - self._renewed_s) * 1e3
                if silent_ms > self.lease_ms:
                    self._disarm(
                        f"the ARM from {self.by} lapsed: no renewal for {silent_ms:.0f} ms "
                        f"(safety.arm_lease_ms = {self.lease_ms:g})"
                    )
            request, self._request = self._request, None
            if self.armed:
                self._answer(request, *self._already()[:2])
            elif not_ready:
                self._answer(request, False, f"not armed: {not_ready}")
            elif self.deadman:
                if self._held and not self._need_release:
                    self._arm("the dead-man button")
            elif request is not None:
                self._arm(request.who)
                if self.lease_ms:
                    self._lease, self._renewed_s = secrets.token_urlsafe(16), self.clock()
                    request.lease = self._lease
                self._answer(request, True, f"armed by {request.who}")
            elif not self.require_person and not self._latched_by_person:
                self._arm("itself (safety.require_arm = false)")
            return self.armed

    def _already(self) -> Answer:
        """To a request while armed: a lease is its holder's alone (to arm too, wait for it)."""
        if self._lease:
            return Answer(False, f"not armed by you: {self.by} holds the ARM")
        return Answer(True, f"already armed (by {self.by})")

    @staticmethod
    def _answer(request: _Request | None, accepted: bool, message: str) -> None:
        if request is not None:
            request.accepted, request.message = accepted, message
            request.answered.set()

    def _arm(self, by: str) -> None:
        self.armed, self.by = True, by
        self._latched_by_person = False

    def _disarm(self, reason: str) -> None:
        self.armed, self.by, self.reason, self._lease = False, "", reason, ""
