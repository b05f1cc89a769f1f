"""One run of the car: a driver, a frame source and an actuator, opened in order, driven by the
loop, closed in reverse, each exit leaving the car stopped. `edge-run` (the car, recordings, dry
runs) and the simulator (`edge.sim`, which brings its own source and VESC) both call
`run_session`; nothing here knows which source or actuator it was given.
"""

from __future__ import annotations

import signal
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import numpy as np

from runtime.config import RunConfig
from runtime.errors import ConfigError
from runtime.frames import FrameSource
from runtime.inference import OnnxPolicy
from runtime.loop import DriveLoop, LoopResult, StopRequest, say_now
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass
class SessionOutcome:
    result: LoopResult
    telemetry: np.ndarray  # the last rows of telemetry (up to the ring buffer's size)


def open_driver(config: RunConfig):
    """The model (`model.path`), or a human on a gamepad (`teleop.device`); and the frame spec
    the source must deliver (the model's, or the camera's default for a human)."""
    from edge.preprocess import FrameSpec

    if config.teleop.device:
        from runtime.gamepad import Gamepad

        return Gamepad(config.teleop), FrameSpec()
    if not config.model.path:
        raise ConfigError("model.path: give the exported model (--model model.onnx), or --teleop DEVICE")
    policy = OnnxPolicy(config.model.path, threads=config.model.threads)
    return policy, policy.metadata.frame


@contextmanager
def stop_on_signals(stop: StopRequest, vesc: Vesc):
    """SIGINT/SIGTERM stop the car at once (from the handler) and end the loop; the previous
    handlers come back on exit."""

    def handle(signum, _frame):
        vesc.stop()
        stop.set(f"signal {signal.Signals(signum).name}")

    previous = {signum: signal.signal(signum, handle) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def run_session(
    config: RunConfig,
    driver,
    source: FrameSource,
    vesc: Vesc,
    max_steps: int | None = None,
    say=say_now,
) -> SessionOutcome:
    """Opens the driver and the source, refuses a source the driver cannot use before the VESC
    is opened, opens the VESC, telemetry and recording, and runs the loop. Raises the
    RuntimeFaults edge-run reports; whatever happens, the car is stopped before this returns."""
    stop = StopRequest()
    human = not isinstance(driver, OnnxPolicy)
    telemetry = Telemetry(config.output.telemetry or None)
    with ExitStack() as stack:
        stack.enter_context(driver)
        stack.enter_context(source)
        driver.check_source(source.info)  # refuse before the VESC is even opened
        stack.enter_context(vesc)
        stack.enter_context(stop_on_signals(stop, vesc))
        stack.enter_context(telemetry)
        recorder = None
        if config.output.record:
            from runtime.record import EpisodeRecorder

            extra = {} if human else {"model": str(driver.path), "architecture": driver.metadata.architecture}
            recorder = EpisodeRecorder(
                config.output.record, source.info, driver="human" if human else "model", extra=extra
            )
            stack.callback(
                lambda: say(f"edge-run: recorded {recorder.frames} frames to {recorder.directory}")
            )
            stack.enter_context(recorder)
        who = f"teleop {config.teleop.device}" if human else driver.name
        info = source.info
        say(f"edge-run: {who} on {info.name} {info.width}x{info.height}@{info.fps:g}, VESC {vesc.port_name}")
        loop = DriveLoop(source, driver, vesc, config, telemetry, recorder, stop, print_fn=say)
        result = loop.run(max_steps)
    return SessionOutcome(result, telemetry.recent(len(telemetry.rows)).copy())
