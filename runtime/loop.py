"""The drive loop: driven by frames, one policy step and one command per fresh frameset.

frame source → policy (preprocessing + inference in one onnxruntime call) → VESC command.
The car moves only while `runtime.arming` says so. Every way out of `run` leaves the car
stopped: the loop stops it on every failure and on the way out, the watchdog when commands go
stale, the Vesc when it closes, the guard process when edge-run dies or freezes.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass

from runtime.arming import Arming
from runtime.config import RunConfig
from runtime.errors import RecordingFailed, SafetyFault, SourceEnded, SourceStalled, UnsafeOutput
from runtime.frames import Driver, Frameset, FrameSource, host_now_ms
from runtime.gamepad import PadState
from runtime.telemetry import Summaries, Telemetry
from runtime.vesc import Command, Vesc
from runtime.watchdog import Watchdog

REOPEN_AFTER_S = 1.0  # a camera silent this long is closed and opened again
say_now = functools.partial(print, flush=True)  # a line for the terminal or the journal, not held back


@dataclass
class LoopResult:
    steps: int = 0
    stalls: int = 0
    drops: int = 0
    late: int = 0  # frames older than camera.max_frame_age_ms: not acted on
    reason: str = "max_steps"  # "max_steps", "signal SIGTERM", "end of recording", ...


class StopRequest:
    """Set by a signal handler, the watchdog or a test; the loop finishes its step and exits."""

    def __init__(self):
        self.event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        self.reason = self.reason or reason
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()


class YoungFrames:
    """The loop's frame source, for frames young enough to act on: `read(started_s)` returns
    the next frameset not older than camera.max_frame_age_ms by its own timestamp (a USB link
    that backs up, a driver that stalls); older ones are counted (`result.late`), said once a
    second and not acted on, and only such frames for camera.timeout_ms is a stall
    (SourceStalled). Sources that cannot tell a frame's age (recordings, the simulator in
    lockstep) pass as they are."""

    def __init__(self, source: FrameSource, camera, result: LoopResult, say, clock):
        self.source, self.camera, self.result, self.say, self.clock = source, camera, result, say, clock
        self._next_said_s = 0.0

    def read(self, started_s: float) -> Frameset:
        camera = self.camera
        while True:
            left_s = camera.timeout_ms / 1000.0 - (self.clock() - started_s)
            frameset = self.source.read(max(left_s, 0.001))
            age_ms = host_now_ms() - frameset.host_time_ms  # NaN where the source cannot tell
            if not age_ms > camera.max_frame_age_ms or not self.source.info.realtime:
                return frameset
            self.result.late += 1
            if self.clock() >= self._next_said_s:
                self.say(f"edge-run: a frame {age_ms:.0f} ms old, past camera.max_frame_age_ms = "
                         f"{camera.max_frame_age_ms}: not acted on ({self.result.late} so far)")  # fmt: skip
                self._next_said_s = self.clock() + 1.0
            if self.clock() - started_s >= camera.timeout_ms / 1000.0:
                raise SourceStalled(f"only frames older than camera.max_frame_age_ms ({age_ms:.0f} ms)")


@dataclass(frozen=True)
class LoopOptions:
    """What a drive attaches to the loop beyond the camera, the driver, the VESC and who arms
    it, each optional."""

    recorder: object = None  # runtime.record.Recorder: every frame and command written
    gamepad: object = None  # runtime.gamepad: the person's pad, polled each step
    notifier: object = None  # systemd's watchdog, told every step that the loop is alive
    preview: object = None  # the dashboard's mailbox: the newest frameset, by reference
    stale_ms: float | None = None  # the watchdog's limit (default safety.stale_ms)
    steering_limits_rad: tuple[float, float] = (-math.inf, math.inf)  # every command held within


class DriveLoop:
    """`run(max_steps)` steps until `max_steps`, a stop request or the end of a recording.

    One step: the person's gamepad (when there is one), the next fresh frameset (a stall stops
    the car), the drops before it, the steering (the policy's, or the person's when they
    override; refused when not finite; within the model's limits; rate-limited), the arming
    decision and the command, the guard's heartbeat, the telemetry row, now and then a summary.
    """

    def __init__(
        self,
        source: FrameSource,
        policy: Driver,
        vesc: Vesc,
        config: RunConfig,
        arming: Arming,
        telemetry: Telemetry | None = None,
        stop: StopRequest | None = None,
        options: LoopOptions = LoopOptions(),
        print_fn=say_now,
        clock=time.perf_counter,
    ):
        self.source, self.policy, self.vesc, self.config, self.arming = source, policy, vesc, config, arming
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.stop = stop if stop is not None else StopRequest()
        self.print, self.clock = print_fn, clock
        self.recorder, self.gamepad, self.notifier = options.recorder, options.gamepad, options.notifier
        self.preview, self.steering_limits_rad = options.preview, options.steering_limits_rad
        self.stale_ms = options.stale_ms or config.safety.stale_ms

    def run(self, max_steps: int | None = None) -> LoopResult:
        """Exceptions (UnsafeOutput from a NaN steering, a SafetyFault, a RecordingFailed, any
        bug) propagate after the car was stopped."""
        self.result = LoopResult()
        self._last_frame_number: int | None = None
        self._last_steering, self._last_time_s = 0.0, None
        self._stalled_since_s = 0.0
        self._stops_seen = self.vesc.stops
        self._armed = False
        self._pad_problem = ""
        self.summaries = Summaries(self.telemetry, self.config.output.summary_s, self.print, self.clock())
        self.young = YoungFrames(self.source, self.config.camera, self.result, self.print, self.clock)
        watchdog = Watchdog(self.vesc, self.stale_ms, on_failure=self.stop.set)
        with watchdog as self._watchdog:
            try:
                while not self.stop.is_set() and (max_steps is None or self.result.steps < max_steps):
                    if not self._step():
                        break
            finally:
                self.vesc.stop("the loop ended")  # first thing on every way out, exceptions included
        if self._watchdog.failure:
            raise SafetyFault(f"{self._watchdog.failure}; the car was stopped")
        if self.stop.is_set():
            self.result.reason = self.stop.reason
        return self.result

    def _step(self) -> bool:
        """One frameset → one command; False at the end of a recording."""
        clock = self.clock
        started_s = clock()
        self._check_safety_layers()
        if self.notifier is not None:
            self.notifier.alive()
        try:
            frameset = self.young.read(started_s)
        except SourceStalled as stall:
            self._on_stall(started_s, str(stall))
            return True
        except SourceEnded as ended:
            self.result.reason = str(ended) or "end of recording"
            return False
        ready_s = clock()
        self._stalled_since_s = 0.0
        if self.preview is not None:
            self.preview.frameset = frameset  # immutable: no copy
        drops = self._count_drops(frameset)
        pad = self._poll_gamepad()  # after the frame came: a release is seen within one frame
        if pad is not None and pad.drop and self.recorder is not None:
            self.print(f"edge-run: {self.recorder.drop_last(self.config.output.drop_last_s)}, by the gamepad")
        steering = self._steer(frameset, ready_s, pad)
        inferred_s = clock()
        command = self._command(steering, pad)
        written_s, age_ms = clock(), host_now_ms() - frameset.host_time_ms
        self._log(frameset, command, steering, drops, (started_s, ready_s, inferred_s, written_s, age_ms))
        self.result.steps += 1
        self.summaries.due(written_s, self.result.stalls, "ARMED" if self._armed else self.arming.status)
        return True

    def _check_safety_layers(self) -> None:
        """The watchdog must be there: without it, end (the way out stops the car). A guard
        that is gone is noticed at the next heartbeat (Vesc.beat raises)."""
        if not self._watchdog.alive:
            reason = self._watchdog.failure or "the watchdog thread is gone"
            raise SafetyFault(f"{reason}; the car was stopped")

    def _poll_gamepad(self) -> PadState | None:
        """The person's state; a stale, dropped or vanished gamepad stops the car (once)."""
        if self.gamepad is None:
            return None
        pad = self.gamepad.poll()
        if pad.problem and pad.problem != self._pad_problem:
            self.vesc.stop(pad.problem)
        self._pad_problem = pad.problem
        return pad

    def _on_stall(self, started_s: float, reason: str) -> None:
        """Stale frames: stop, forget the state, wait for fresh frames (and a person). A camera
        silent for REOPEN_AFTER_S is restarted (it may have been unplugged) and checked against
        the model again."""
        self.vesc.stop(f"camera stalled ({reason})")
        self.vesc.beat(driving=False)
        self.policy.reset()
        self.result.stalls += 1
        self._stalled_since_s = self._stalled_since_s or started_s
        self._last_frame_number = None
        self._update_arming(valid_step=False, pad=None)
        if self.clock() - self._stalled_since_s >= REOPEN_AFTER_S:
            if self.source.reopen():
                self.policy.check_source(self.source.info)  # the camera that came back must fit
            self._stalled_since_s = 0.0

    def _count_drops(self, frameset: Frameset) -> int:
        """Frames missed before this one: the gap in the device's frame numbers."""
        last, self._last_frame_number = self._last_frame_number, frameset.frame_number
        drops = 0 if last is None else max(frameset.frame_number - last - 1, 0)
        self.result.drops += drops
        return drops

    def _steer(self, frameset: Frameset, ready_s: float, pad: PadState | None) -> float:
        """The policy's steering angle (the person's when they override), refused when not
        finite, kept within the model's limits, then rate-limited."""
        steering = self._asked = self.policy.step(frameset)  # what the model (or a driver) asked
        self._person = pad is not None and pad.override
        if self._person:
            steering = pad.steering_rad
        if not math.isfinite(steering):
            self.policy.reset()
            raise UnsafeOutput(f"model produced steering {steering} at frame {frameset.frame_number}")
        low, high = self.steering_limits_rad
        steering = min(max(steering, low), high)
        max_rate = self.config.steering.max_rate_rad_s
        if max_rate > 0 and self._last_time_s is not None:
            limit = max_rate * (ready_s - self._last_time_s)
            steering = min(max(steering, self._last_steering - limit), self._last_steering + limit)
        self._last_steering, self._last_time_s = steering, ready_s
        return steering

    def _update_arming(self, valid_step: bool, pad: PadState | None) -> bool:
        """Tells the arming rule what happened since the last step; makes the Vesc follow it."""
        vesc = self.vesc
        stop_reason = ""
        if vesc.stops != self._stops_seen:  # stopped since the last step, by anyone
            stop_reason, self._stops_seen = vesc.last_stop_reason, vesc.stops
        deadman = None if pad is None or pad.problem else pad.deadman  # a stale pad tells nothing
        released = pad is not None and pad.released
        armed = self.arming.update(valid_step, stop_reason, deadman, vesc.reports.fault(), released)
        if armed and not vesc.may_move and not vesc.allow_motion(self._stops_seen):
            armed = False  # a stop came in between: the next step learns why
        elif not armed and vesc.may_move:
            vesc.stop(self.arming.reason)
            self._stops_seen = vesc.stops
        return armed

    def _command(self, steering: float, pad: PadState | None) -> Command | None:
        """Servo always; duty only while armed. None while the port is down."""
        armed = self._update_arming(valid_step=True, pad=pad)
        throttle = pad.throttle if pad is not None and pad.override else self.policy.throttle
        if armed and not self._armed:  # the guard hears that the car drives before it does
            self.vesc.beat(driving=True)
        command = self.vesc.drive(steering, moving=armed, throttle=throttle)
        self._armed = armed and command is not None and self.vesc.may_move
        self.vesc.beat(driving=self._armed)
        return command

    def _log(self, frameset: Frameset, command: Command | None, steering: float, drops: int, times) -> None:
        """The telemetry row and the recording; a drive whose either failed (a full disk) ends."""
        values = self.vesc.reports.values
        row = self.telemetry.row()
        fill_row(row, frameset, command, steering, drops, times, self._armed, self.vesc.stops, values)
        self.telemetry.commit()
        if self.recorder is not None:
            self.recorder.write(frameset, steering, command, values, self._asked, self._person)
        if failure := self.telemetry.failure or getattr(self.recorder, "failure", ""):  # the way out stops
            raise RecordingFailed(f"{failure}; the car was stopped")


def fill_row(
    row, frameset: Frameset, command: Command | None, steering: float, drops: int, times, armed: bool,
    stops: int, values,
) -> None:  # fmt: skip
    """One step's telemetry row: the frame, the step's times (`times`: started, frame ready,
    inferred, written, and the frame's age when written), what was sent, and what the VESC last
    said (`values`, or None)."""
    started_s, ready_s, inferred_s, written_s, age_ms = times
    row["frame_number"] = frameset.frame_number
    row["timestamp_ms"] = frameset.timestamp_ms
    row["host_s"] = written_s
    row["wait_ms"] = (ready_s - started_s) * 1e3
    row["infer_ms"] = (inferred_s - ready_s) * 1e3
    row["write_ms"] = (written_s - inferred_s) * 1e3
    row["total_ms"] = (written_s - ready_s) * 1e3
    row["frame_age_ms"] = age_ms
    row["steering_rad"] = steering
    row["servo"] = command.servo if command else math.nan
    row["duty"] = command.duty if command else 0.0
    row["drops"] = drops
    row["armed"] = armed
    row["stops"] = stops
    if values is not None:
        row["vesc_voltage_v"], row["vesc_erpm"] = values.voltage_in_v, values.erpm
        row["vesc_current_a"], row["vesc_fault"] = values.current_motor_a, values.fault_code
    else:
        row["vesc_voltage_v"] = row["vesc_erpm"] = row["vesc_current_a"] = math.nan
        row["vesc_fault"] = 0
