"""The drive loop: driven by frames, one policy step and one command per fresh frameset.

frame source → policy (preprocessing + inference in one onnxruntime call) → VESC command.
Every way out of `run` leaves the car at zero duty and neutral servo: the Vesc context stops
it on exit, the watchdog stops it when commands go stale, and failures stop it first.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass

from runtime.config import RunConfig
from runtime.errors import SourceEnded, SourceStalled, UnsafeOutput
from runtime.frames import FrameSource
from runtime.policy import OnnxPolicy
from runtime.safety import Watchdog
from runtime.telemetry import Telemetry, summary_line
from runtime.vesc import Vesc

REOPEN_AFTER_S = 1.0  # a camera silent this long is closed and opened again
NON_REALTIME_STALE_MS = 5000  # the watchdog with recordings and the simulator (see DriveLoop.run)


@dataclass
class LoopResult:
    steps: int
    stalls: int
    drops: int
    reason: str  # "max_steps", "signal SIGTERM", "end of recording", ...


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


def install_signal_handlers(stop: StopRequest, vesc: Vesc) -> None:
    """SIGINT/SIGTERM stop the car at once (from the handler) and end the loop."""

    def handle(signum, _frame):
        vesc.stop()
        stop.set(f"signal {signal.Signals(signum).name}")

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, handle)


class DriveLoop:
    def __init__(
        self,
        source: FrameSource,
        policy: OnnxPolicy,
        vesc: Vesc,
        config: RunConfig,
        telemetry: Telemetry | None = None,
        recorder=None,
        stop: StopRequest | None = None,
        print_fn=print,
        clock=time.perf_counter,
    ):
        self.source, self.policy, self.vesc, self.config = source, policy, vesc, config
        self.telemetry = telemetry if telemetry is not None else Telemetry()
        self.recorder = recorder
        self.stop = stop if stop is not None else StopRequest()
        self.print = print_fn
        self.clock = clock

    def run(self, max_steps: int | None = None) -> LoopResult:
        """Steps until `max_steps`, a stop request or the end of a recording. Exceptions
        (UnsafeOutput from a NaN steering, any bug) propagate after the car was stopped."""
        result = LoopResult(steps=0, stalls=0, drops=0, reason="max_steps")
        # A source played frame by frame (a recording, the simulator in lockstep) is not bound
        # to the wall clock: a frame slow to render or decode is not a hung loop, and a stop
        # there would reach the simulated car. A hung loop is still caught, later.
        stale_ms = self.config.safety.stale_ms if self.source.info.realtime else NON_REALTIME_STALE_MS
        with Watchdog(self.vesc, stale_ms) as watchdog:
            try:
                self._steps(watchdog, max_steps, result)
            finally:
                self.vesc.stop()  # first thing on every way out, exceptions included
        if self.stop.is_set():
            result.reason = self.stop.reason
        return result

    def _steps(self, watchdog: Watchdog, max_steps: int | None, result: LoopResult) -> None:
        config, policy, vesc, telemetry, clock = (
            self.config,
            self.policy,
            self.vesc,
            self.telemetry,
            self.clock,
        )
        timeout_s = config.camera.timeout_ms / 1000.0
        arm_frames = config.safety.arm_frames
        max_rate = config.steering.max_rate_rad_s
        summary_s = config.output.summary_s
        valid_steps = 0
        last_frame_number = None
        last_steering, last_time_s = 0.0, None
        watchdog_seen = reconnects_seen = 0
        next_summary_s, summary_from = clock() + summary_s, 0
        stalled_since_s = 0.0
        while not self.stop.is_set() and (max_steps is None or result.steps < max_steps):
            start_s = clock()
            try:
                frameset = self.source.read(timeout_s)
            except SourceStalled:
                # Stale frames: stop, forget the state, re-arm only on fresh frames. A camera
                # silent for REOPEN_AFTER_S is restarted (it may have been unplugged).
                vesc.stop()
                policy.reset()
                result.stalls += 1
                stalled_since_s = stalled_since_s or start_s
                valid_steps, last_frame_number = 0, None
                if clock() - stalled_since_s >= REOPEN_AFTER_S:
                    self.source.reopen()
                    stalled_since_s = 0.0
                continue
            except SourceEnded as ended:
                result.reason = str(ended) or "end of recording"
                return
            ready_s = clock()
            stalled_since_s = 0.0
            drops = 0
            if last_frame_number is not None:
                drops = max(frameset.frame_number - last_frame_number - 1, 0)
            last_frame_number = frameset.frame_number
            result.drops += drops

            steering = policy.step(frameset)
            inferred_s = clock()
            if not math.isfinite(steering):
                policy.reset()
                raise UnsafeOutput(f"model produced steering {steering} at frame {frameset.frame_number}")
            if max_rate > 0 and last_time_s is not None:
                limit = max_rate * (ready_s - last_time_s)
                steering = min(max(steering, last_steering - limit), last_steering + limit)
            last_steering, last_time_s = steering, ready_s

            if watchdog.fired != watchdog_seen or vesc.reconnects != reconnects_seen:
                watchdog_seen, reconnects_seen = watchdog.fired, vesc.reconnects
                valid_steps = 0  # the car was stopped behind the loop's back: re-arm
            valid_steps += 1
            armed = valid_steps > arm_frames
            command = vesc.drive(steering, moving=armed, throttle=policy.throttle)
            written_s = clock()
            if command is None:
                valid_steps = 0  # port down: nothing was sent

            row = telemetry.row()
            row["frame_number"] = frameset.frame_number
            row["timestamp_ms"] = frameset.timestamp_ms
            row["host_s"] = written_s
            row["wait_ms"] = (ready_s - start_s) * 1e3
            row["infer_ms"] = (inferred_s - ready_s) * 1e3
            row["write_ms"] = (written_s - inferred_s) * 1e3
            row["total_ms"] = (written_s - ready_s) * 1e3
            row["steering_rad"] = steering
            row["servo"] = command.servo if command else math.nan
            row["duty"] = command.duty if command else 0.0
            row["drops"] = drops
            row["armed"] = armed and command is not None
            telemetry.commit()
            if self.recorder is not None:
                self.recorder.write(frameset, steering, command)
            result.steps += 1

            if summary_s and written_s >= next_summary_s:
                rows = telemetry.recent(telemetry.count - summary_from)
                self.print(summary_line(rows, summary_s, result.stalls), flush=True)
                summary_from = telemetry.count
                next_summary_s = written_s + summary_s
