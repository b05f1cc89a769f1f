"""`edge-run`: the daemon on the car. Camera (or a recording) → model → VESC.

Exit codes: 0 after a signal, `--max-steps` or the end of a recording; 1 when the loop failed
(a non-finite steering angle, an error while driving); 2 for bad input (config, model,
camera, serial port), in which case the motor was never commanded.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from edge.preprocess import FrameSpec
from runtime.config import RunConfig, load_config
from runtime.errors import ConfigError, RuntimeFault
from runtime.frames import FrameSource
from runtime.loop import DriveLoop, LoopResult, StopRequest, install_signal_handlers
from runtime.policy import OnnxPolicy
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edge-run", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="TOML file with every setting (see runtime/deploy/car.toml)")
    parser.add_argument("--model", help="exported ONNX model (overrides model.path)")
    parser.add_argument("--port", help="VESC serial port (overrides vesc.port)")
    parser.add_argument("--source", choices=("realsense", "bag", "synthetic", "sim"), help="frame source")
    parser.add_argument(
        "--sim", metavar="TRACK", help="drive the simulated car on TRACK; implies --source sim"
    )
    parser.add_argument("--laps", type=float, help="simulated laps before the run ends (sim.laps)")
    parser.add_argument("--plot", metavar="PNG", help="with --sim: the trajectory over the track map")
    parser.add_argument("--bag", help="replay a RealSense recording (.bag/.db3); implies --source bag")
    parser.add_argument("--fps", type=int, help="camera frame rate (30 or 60)")
    parser.add_argument("--duty", type=float, help="constant duty cycle while armed (speed.mode duty)")
    parser.add_argument("--record", metavar="DIR", help="record episodes (frames + commands) under DIR")
    parser.add_argument("--telemetry", metavar="FILE", help="per-step log (read with runtime.telemetry)")
    parser.add_argument(
        "--teleop", metavar="DEVICE", help="drive by hand from /dev/input/eventN, not the model"
    )
    parser.add_argument("--max-steps", type=int, help="stop after this many steps")
    return parser


def make_source(config: RunConfig, frame: FrameSpec) -> FrameSource:
    kind = config.camera.source
    if kind == "bag":
        from runtime.realsense import RecordingSource

        return RecordingSource(config.camera.bag, align_depth_to_color=frame.depth_aligned_to_color)
    if kind == "synthetic":
        from runtime.synthetic import SyntheticSource

        return SyntheticSource(frame, fps=config.camera.fps)
    if kind == "sim":
        return make_simulation(config, frame)
    from runtime.realsense import RealSenseSource

    return RealSenseSource(
        frame.raw_width,
        frame.raw_height,
        config.camera.fps,
        align_depth_to_color=frame.depth_aligned_to_color,
        serial=config.camera.serial,
    )


def make_simulation(config: RunConfig, frame: FrameSpec):
    """The simulated car (its VESC on a pseudo-terminal) rendering the model's raw resolution."""
    try:
        from edge.sim.car import CarParameters
        from edge.sim.devices import Simulation
        from edge.sim.track import Track, TrackError
        from edge.sim.world import CameraModel
    except ImportError as error:
        raise ConfigError(f"the simulator needs its extra: pip install 'edge-drive[sim]' ({error})") from None
    try:
        track = Track.load(config.sim.track)
    except TrackError as error:
        raise ConfigError(f"sim.track: {error}") from None
    return Simulation(
        track,
        CameraModel(width=frame.raw_width, height=frame.raw_height),
        fps=config.camera.fps,
        laps=config.sim.laps,
        steering=config.steering,
        car=CarParameters(actuation_delay_s=config.sim.actuation_delay_ms / 1000.0),
        noise_variance=config.sim.noise_variance,
        delivered_fps=config.sim.delivered_fps,
    )


def make_driver(config: RunConfig):
    """The model, or a human on a gamepad; and the frame spec the source must deliver."""
    if config.teleop.device:
        from runtime.teleop import GamepadTeleop

        return GamepadTeleop(config.teleop), FrameSpec()
    if not config.model.path:
        raise ConfigError("model.path: give the exported model (--model model.onnx), or --teleop DEVICE")
    policy = OnnxPolicy(config.model.path, threads=config.model.threads)
    return policy, policy.metadata.frame


@dataclass
class DriveOutcome:
    result: LoopResult
    report: object | None  # the simulator's SimReport with --sim
    telemetry: np.ndarray  # the last rows of telemetry (up to the ring buffer's size)


def run(config: RunConfig, max_steps: int | None = None) -> int:
    outcome = drive(config, max_steps)
    result = outcome.result
    counts = f"{result.steps} steps, {result.drops} dropped frames, {result.stalls} stalls"
    print(f"edge-run: stopped ({result.reason}) after {counts}")
    return 0


def drive(config: RunConfig, max_steps: int | None = None) -> DriveOutcome:
    """The whole run: source, driver, VESC, loop; raises the errors `main` reports."""
    driver, frame = make_driver(config)
    human = not isinstance(driver, OnnxPolicy)
    with make_source(config, frame) as source:
        if not human:
            driver.check_source(source.info)  # refuse before the VESC is even opened
        stop = StopRequest()
        telemetry = Telemetry(config.output.telemetry or None)
        recorder = None
        port = getattr(source, "port", config.vesc.port)  # the simulator brings its own VESC
        vesc = Vesc(port, config.steering, config.speed, config.vesc.baud)
        with vesc:
            install_signal_handlers(stop, vesc)
            if config.output.record:
                from runtime.record import EpisodeRecorder

                extra = (
                    {} if human else {"model": str(driver.path), "architecture": driver.metadata.architecture}
                )
                recorder = EpisodeRecorder(
                    config.output.record, source.info, driver="human" if human else "model", extra=extra
                )
            who = "teleop " + config.teleop.device if human else driver.metadata.architecture
            info = source.info
            print(
                f"edge-run: {who} on {info.name} {info.width}x{info.height}@{info.fps:g}, VESC {port}",
                flush=True,
            )
            loop = DriveLoop(source, driver, vesc, config, telemetry, recorder, stop)
            try:
                result = loop.run(max_steps)
            finally:
                telemetry.close()
                if recorder is not None:
                    recorder.close()
                    print(f"edge-run: recorded {recorder.frames} frames to {recorder.directory}", flush=True)
        report = getattr(source, "report", None)
        if report is not None:
            print(report.summary(), flush=True)
            if config.sim.plot:
                report.plot(source.track, config.sim.plot)
                print(f"edge-run: wrote {config.sim.plot}", flush=True)
    return DriveOutcome(result, report, telemetry.recent(len(telemetry.rows)).copy())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides = {
        "model.path": args.model,
        "vesc.port": args.port,
        "camera.source": "bag" if args.bag else "sim" if args.sim else args.source,
        "sim.track": args.sim,
        "sim.laps": args.laps,
        "sim.plot": args.plot,
        "camera.bag": args.bag,
        "camera.fps": args.fps,
        "speed.duty": args.duty,
        "output.record": args.record,
        "output.telemetry": args.telemetry,
        "teleop.device": args.teleop,
    }
    try:
        config = load_config(args.config, overrides)
        return run(config, args.max_steps)
    except RuntimeFault as error:
        print(f"edge-run: error: {error}", file=sys.stderr, flush=True)
        return error.exit_code


if __name__ == "__main__":
    sys.exit(main())
