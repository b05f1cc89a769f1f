"""`edge-run`: the daemon on the car. Camera (or a recording) → model → VESC.

Exit codes: 0 after a signal, `--max-steps` or the end of a recording; 1 when the loop failed
(a non-finite steering angle, an error while driving); 2 for bad input (config, model,
camera, serial port), in which case the motor was never commanded.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from edge.preprocess import FrameSpec
from runtime.config import RunConfig, load_config
from runtime.errors import ConfigError, RuntimeFault
from runtime.frames import FrameSource
from runtime.session import open_driver, run_session
from runtime.vesc import Vesc

# Sources that bring their own actuator (the simulator, in edge.sim) are found by name in this
# entry-point group: each is `run(config, max_steps) -> SessionOutcome`. The car's runtime
# names none of them.
RIGS = "edge_drive.rigs"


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
        from runtime.synthetic_camera import SyntheticCamera

        return SyntheticCamera(frame, fps=config.camera.fps)
    from runtime.realsense import RealSenseSource

    return RealSenseSource(
        frame.raw_width,
        frame.raw_height,
        config.camera.fps,
        align_depth_to_color=frame.depth_aligned_to_color,
        serial=config.camera.serial,
    )


def rig(name: str):
    """The run function of the rig `name` (entry-point group RIGS)."""
    found = entry_points(group=RIGS, name=name)
    if not found:
        raise ConfigError(f"camera.source = {name!r}: not installed; pip install 'edge-drive[{name}]'")
    return next(iter(found)).load()


def run(config: RunConfig, max_steps: int | None = None) -> int:
    if config.camera.source == "sim":
        outcome = rig("sim")(config, max_steps)
    else:
        driver, frame = open_driver(config)
        vesc = Vesc(config.vesc.port, config.steering, config.speed, config.vesc.baud)
        outcome = run_session(config, driver, make_source(config, frame), vesc, max_steps)
    result = outcome.result
    counts = f"{result.steps} steps, {result.drops} dropped frames, {result.stalls} stalls"
    print(f"edge-run: stopped ({result.reason}) after {counts}")
    return 0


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
