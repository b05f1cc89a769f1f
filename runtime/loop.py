"""The drive loop: driven by frames, one policy step and one command per fresh frameset.

frame source → policy (preprocessing + inference in one onnxruntime call) → VESC command.
Every way out of `run` leaves the car at zero duty and neutral servo: the loop stops it on
every way out and on every failure, the watchdog when commands go stale, the Vesc context on
exit.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass

from runtime.config import RunConfig
from runtime.errors import SourceEnded, SourceStalled, UnsafeOutput
from runtime.frames import Frameset, FrameSource
from runtime.telemetry import Telemetry, summary_line
from runtime.vesc import Command, Vesc
from runtime.watchdog import Watchdog

REOPEN_AFTER_S = 1.0  # a camera silent this long is closed and opened again
NON_REALTIME_STALE_MS = 5000  # the watchdog with recordings and the simulator (see DriveLoop.run)
say_now = functools.partial(print, flush=True)  # a line for the terminal or the journal, not held back


@dataclass
class LoopResult:
    steps: int = 0
    stalls: int = 0
    drops: int = 0
    reason: str = "max_steps"  # "max_steps", "signal SIGTERM", "end of recording", ...


class StopRequest:
    """Set by a signal handler (or a test); the loop finishes its step and exits."""

    def __init__(self):
        self.event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        self.reason = self.reason or reason
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()


class DriveLoop:
    """`run(max_steps)` steps until `max_steps`, a stop request or the end of a recording.

    One step: the next fresh frameset (a stall stops the car), the drops before it, the
    policy's steering (checked, rate-limited), the command (moving only once armed), the
    telemetry row, now and then a summary line.
    """

    def __init__(
        self,
        source: FrameSource,
        policy,
        vesc: Vesc,
        config: RunConfig,
        telemetry: Telemetry | None = None,
        recorder=None,
        stop: StopRequest | None = None,
        print_fn=say_now,
        clock=time.perf_counter,
    ):
        self.source, self.policy, self.vesc, self.config = source, policy, vesc, config
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.recorder = recorder
        self.stop = stop if stop is not None else StopRequest()
        self.print = print_fn
        self.clock = clock

    def run(self, max_steps: int | None = None) -> LoopResult:
        """Exceptions (UnsafeOutput from a NaN steering, any bug) propagate after the car was
        stopped."""
        self.result = LoopResult()
        self._valid_steps = 0
        self._last_frame_number: int | None = None
        self._last_steering, self._last_time_s = 0.0, None
        self._stalled_since_s = 0.0
        self._summary_from, self._next_summary_s = 0, self.clock() + self.config.output.summary_s
        # A source played frame by frame (a recording, the simulator in lockstep) is not bound
        # to the wall clock: a frame slow to render or decode is not a hung loop, and a stop
        # there would reach the simulated car. A hung loop is still caught, later.
        stale_ms = self.config.safety.stale_ms if self.source.info.realtime else NON_REALTIME_STALE_MS
        with Watchdog(self.vesc, stale_ms) as self._watchdog:
            self._interruptions = self._count_interruptions()
            try:
                while not self.stop.is_set() and (max_steps is None or self.result.steps < max_steps):
                    if not self._step():
                        break
            finally:
                self.vesc.stop()  # first thing on every way out, exceptions included
        if self.stop.is_set():
            self.result.reason = self.stop.reason
        return self.result

    def _step(self) -> bool:
        """One frameset → one command; False at the end of a recording."""
        clock = self.clock
        started_s = clock()
        try:
            frameset = self.source.read(self.config.camera.timeout_ms / 1000.0)
        except SourceStalled:
            self._on_stall(started_s)
            return True
        except SourceEnded as ended:
            self.result.reason = str(ended) or "end of recording"
            return False
        ready_s = clock()
        self._stalled_since_s = 0.0
        drops = self._count_drops(frameset)
        steering = self._steer(frameset, ready_s)
        inferred_s = clock()
        command = self._command(steering)
        written_s = clock()
        self._log(frameset, command, steering, drops, (started_s, ready_s, inferred_s, written_s))
        self.result.steps += 1
        if self.config.output.summary_s and written_s >= self._next_summary_s:
            self._summarize(written_s)
        return True

    def _on_stall(self, started_s: float) -> None:
        """Stale frames: stop, forget the state, re-arm only on fresh frames. A camera silent
        for REOPEN_AFTER_S is restarted (it may have been unplugged)."""
        self.vesc.stop()
        self.policy.reset()
        self.result.stalls += 1
        self._stalled_since_s = self._stalled_since_s or started_s
        self._valid_steps, self._last_frame_number = 0, None
        if self.clock() - self._stalled_since_s >= REOPEN_AFTER_S:
            self.source.reopen()
            self._stalled_since_s = 0.0

    def _count_drops(self, frameset: Frameset) -> int:
        """Frames missed before this one: the gap in the device's frame numbers."""
        drops = 0
        if self._last_frame_number is not None:
            drops = max(frameset.frame_number - self._last_frame_number - 1, 0)
        self._last_frame_number = frameset.frame_number
        self.result.drops += drops
        return drops

    def _steer(self, frameset: Frameset, ready_s: float) -> float:
        """The policy's steering angle, refused when not finite, then rate-limited."""
        steering = self.policy.step(frameset)
        if not math.isfinite(steering):
            self.policy.reset()
            raise UnsafeOutput(f"model produced steering {steering} at frame {frameset.frame_number}")
        max_rate = self.config.steering.max_rate_rad_s
        if max_rate > 0 and self._last_time_s is not None:
            limit = max_rate * (ready_s - self._last_time_s)
            steering = min(max(steering, self._last_steering - limit), self._last_steering + limit)
        self._last_steering, self._last_time_s = steering, ready_s
        return steering

    def _count_interruptions(self) -> tuple[int, int]:
        return self._watchdog.fired, self.vesc.reconnects

    def _command(self, steering: float) -> Command | None:
        """Servo always; duty only once `arm_frames` valid steps passed since the start or the
        last stop behind the loop's back (watchdog, reconnect). None while the port is down."""
        interruptions = self._count_interruptions()
        if interruptions != self._interruptions:
            self._interruptions = interruptions
            self._valid_steps = 0
        self._valid_steps += 1
        armed = self._valid_steps > self.config.safety.arm_frames
        command = self.vesc.drive(steering, moving=armed, throttle=self.policy.throttle)
        if command is None:
            self._valid_steps = 0  # port down: nothing was sent
        self._armed = armed and command is not None
        return command

    def _log(self, frameset: Frameset, command: Command | None, steering: float, drops: int, times) -> None:
        started_s, ready_s, inferred_s, written_s = times
        row = self.telemetry.row()
        row["frame_number"] = frameset.frame_number
        row["timestamp_ms"] = frameset.timestamp_ms
        row["host_s"] = written_s
        row["wait_ms"] = (ready_s - started_s) * 1e3
        row["infer_ms"] = (inferred_s - ready_s) * 1e3
        row["write_ms"] = (written_s - inferred_s) * 1e3
        row["total_ms"] = (written_s - ready_s) * 1e3
        row["steering_rad"] = steering
        row["servo"] = command.servo if command else math.nan
        row["duty"] = command.duty if command else 0.0
        row["drops"] = drops
        row["armed"] = self._armed
        self.telemetry.commit()
        if self.recorder is not None:
            self.recorder.write(frameset, steering, command)

    def _summarize(self, now_s: float) -> None:
        telemetry = self.telemetry
        rows = telemetry.recent(telemetry.count - self._summary_from)
        self.print(summary_line(rows, self.config.output.summary_s, self.result.stalls))
        self._summary_from = telemetry.count
        self._next_summary_s = now_s + self.config.output.summary_s
