"""`edge-run`: the daemon on the car. Camera (or a recording) → model → VESC.

    edge-run [--config car.toml] [--model M.onnx] …   drive (the car waits for a person to arm)
    edge-run arm | stop | status [--config car.toml] [--socket PATH]   talk to the running edge-run
    edge-run stop --vesc [--config car.toml] [--port PORT]   the stop written to the VESC itself

Exit codes: 0 after SIGINT/SIGTERM, `--max-steps` or the end of a recording; 1 when driving
failed (a non-finite steering angle, an error, a lost safety layer, another signal, a final
stop that did not reach the VESC); 2 for bad input (config, model, camera, serial port), in
which case the motor was never commanded.
"""

from __future__ import annotations

import argparse
import errno
import faulthandler
import json
import sys
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from edge.errors import EdgeError
from runtime.config import RunConfig, load_config
from runtime.errors import ConfigError, RuntimeFault
from runtime.frames import Driver

if TYPE_CHECKING:
    from edge.preprocess import FrameSpec
    from runtime.frames import FrameSource

# Sources that bring their own actuator (the simulator, in edge.sim) are found by name in this
# entry-point group: each is `run(config, max_steps) -> SessionOutcome`. The car's runtime
# names none of them.
RIGS = "edge_drive.rigs"


def trained_duty(config: RunConfig) -> float:
    """The duty a simulated drive goes at without --duty: the model's trained duty
    (`ModelMetadata.trained_duty`), else speed.duty; it passes the same checks as any
    speed.duty (safety.max_duty)."""
    from edge.metadata import read_metadata

    try:
        duty = read_metadata(config.model.path).trained_duty
    except EdgeError:
        return config.speed.duty  # the model is refused with its own message when it opens
    return config.speed.duty if duty is None else duty


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="edge-run", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="TOML file with every setting (see runtime/deploy/car.toml)")
    parser.add_argument("--model", help="exported ONNX model (overrides model.path)")
    parser.add_argument(
        "--port",
        help="VESC serial port (overrides vesc.port); --bag and --source synthetic need it to drive one",
    )
    parser.add_argument("--source", choices=("realsense", "bag", "synthetic", "sim"), help="frame source")
    parser.add_argument(
        "--sim", metavar="TRACK", help="drive the simulated car on TRACK; implies --source sim"
    )
    parser.add_argument("--laps", type=float, help="simulated laps before the run ends (sim.laps)")
    parser.add_argument("--plot", metavar="PNG", help="with --sim: the trajectory over the track map")
    parser.add_argument("--bag", help="replay a RealSense recording (.bag/.db3); implies --source bag")
    parser.add_argument("--fps", type=int, help="camera frame rate (30 or 60)")
    parser.add_argument(
        "--duty",
        type=float,
        help="constant duty cycle while armed (speed.mode duty); with --sim, default: the model's "
        "training duty",
    )
    parser.add_argument("--record", metavar="DIR", help="record episodes (frames + commands) under DIR")
    parser.add_argument("--telemetry", metavar="FILE", help="per-step log (read with runtime.telemetry)")
    parser.add_argument(
        "--teleop",
        metavar="DEVICE",
        help="a gamepad (/dev/input/eventN): the model's dead-man and override; without --model, the driver",
    )
    parser.add_argument(
        "--dashboard", metavar="[HOST:]PORT", help="serve the web dashboard (127.0.0.1 unless HOST is given)"
    )
    parser.add_argument(
        "--version", action="store_true", help="the versions of everything that matters on the car"
    )
    parser.add_argument("--max-steps", type=int, help="stop after this many steps")
    return parser


def aligns_depth(config: RunConfig, driver: Driver, frame: FrameSpec) -> bool:
    """Whether librealsense aligns depth to color: when the model was trained on aligned depth
    (unless its graph aligns it, at model resolution) or a recording is kept (training data),
    not for an RGB model that records nothing; the
    alignment of an 848×480 frameset costs several ms on the loop thread (docs/benchmarks.md)."""
    return (
        frame.depth_aligned_to_color
        and not frame.aligns_in_graph
        and (driver.uses_depth or bool(config.output.record))
    )


def make_source(config: RunConfig, frame: FrameSpec, align: bool) -> FrameSource:
    """The frame source of `camera.source`; `align` aligns depth to color (aligns_depth)."""
    kind = config.camera.source
    if kind == "bag":
        from runtime.realsense import RecordingSource

        return RecordingSource(config.camera.bag, align_depth_to_color=align)
    if kind == "synthetic":
        from runtime.synthetic_camera import SyntheticCamera

        return SyntheticCamera(frame, fps=config.camera.fps)
    from runtime.realsense import RealSenseSource

    return RealSenseSource(
        frame.raw_width,
        frame.raw_height,
        config.camera.fps,
        align_depth_to_color=align,
        serial=config.camera.serial,
    )


def rig(name: str):
    """The run function of the rig `name` (entry-point group RIGS)."""
    found = entry_points(group=RIGS, name=name)
    if not found:
        raise ConfigError(f"camera.source = {name!r}: not installed; pip install 'edge-drive[{name}]'")
    return next(iter(found)).load()


def run(config: RunConfig, max_steps: int | None = None, port_given: bool = False) -> int:
    # Imported here, not at the top: `edge-run stop --vesc` (systemd's ExecStopPost, while the
    # car has no one commanding it) starts in a third of the time without numpy and the session.
    from runtime.session import REQUESTED_STOPS, open_driver, run_session

    if config.camera.source == "sim":
        outcome = rig("sim")(config, max_steps)
    else:
        driver, frame, gamepad = open_driver(config)
        port, notice = config.vesc.port, ""
        if config.camera.source in ("bag", "synthetic"):
            # Frames that are not the scene in front of the car never move its motor, unless
            # a person names the port; then they hear about it.
            port = config.vesc.port if port_given else None
            if port is not None:
                notice = (
                    f"edge-run: WARNING: driving the VESC on {port} from {config.camera.source} frames, not "
                    "from the camera in front of the car: keep the wheels off the ground"
                )
        source = make_source(config, frame, aligns_depth(config, driver, frame))
        outcome = run_session(config, driver, source, port, gamepad, max_steps, notice=notice)
    result = outcome.result
    counts = f"{result.steps} steps, {result.drops} dropped frames, {result.stalls} stalls"
    print(f"edge-run: stopped ({result.reason}) after {counts}", flush=True)
    signalled = result.reason.startswith("signal ")
    if not outcome.final_stop_delivered or (signalled and result.reason[7:] not in REQUESTED_STOPS):
        return 1
    return 0


def stop_vesc(args) -> int:
    """`edge-run stop --vesc`: zero duty and the neutral servo written to the VESC port itself,
    for when edge-run and its guard are gone (systemd runs it, as root, after the unit's last
    process, whatever killed them). A port held exclusively (TIOCEXCL, EBUSY) refuses anyone but
    root: a live guard, or any other program that still has the tty open, keeps edge-run's claim."""
    import serial

    from runtime.config import stop_settings
    from runtime.vesc import stop_bytes

    # Not load_config: a config edited into something it refuses must not keep the stop in.
    config, problems = stop_settings(args.config, args.port)
    for problem in problems:
        print(f"edge-run stop --vesc: warning: {problem}", file=sys.stderr)
    try:
        with serial.Serial(config.vesc.port, config.vesc.baud, write_timeout=0.5) as port:
            port.write(stop_bytes(config.steering, config.speed))
            port.flush()
    except (serial.SerialException, OSError) as error:
        busy = "busy" in str(error).lower() or getattr(error, "errno", None) == errno.EBUSY
        if busy:
            why = "edge-run's guard, if alive, stops the car; else run this as root, who may write to it"
            print(f"edge-run: error: stop --vesc: {config.vesc.port} is held exclusively ({why})",
                  file=sys.stderr)  # fmt: skip
            return 1
        print(f"edge-run: error: stop --vesc: cannot write to {config.vesc.port} ({error})", file=sys.stderr)
        return 1
    print(f"edge-run stop --vesc: zero duty and the neutral servo written to {config.vesc.port}")
    return 0


def control(args) -> int:
    """`edge-run arm | stop | status`: one request to the running edge-run (ARM: held while this
    runs)."""
    from runtime.control import ask, socket_path

    path = args.socket or socket_path(load_config(args.config).safety.control_socket)
    if args.request == "arm":
        return hold_arm(path)
    reply = ask(path, args.request)
    if args.request == "status":
        print(json.dumps(reply, indent=2))
    else:
        print(f"edge-run {args.request}: {reply.get('message', '')} ({reply.get('state', '')})")
    return 0 if reply.get("ok") else 1


def hold_arm(path) -> int:
    """`edge-run arm`: the car stays armed while this command runs. Ctrl-C, SIGTERM or a closed
    terminal (SIGHUP) ends it, and so does being killed: the connection closes, the car
    disarms. 0 when the person ended it, 1 when edge-run refused or disarmed."""
    import signal

    from runtime.control import ArmHold

    with ArmHold(path) as hold:
        print(f"edge-run arm: {hold.reply.get('message', '')} ({hold.reply.get('state', '')})", flush=True)
        if not hold.armed:
            return 1
        print("edge-run arm: the car stays armed while this runs; Ctrl-C disarms it", flush=True)
        # SIGINT too, explicitly: a shell that starts a command in the background without job
        # control leaves it ignored, and the process would otherwise inherit that
        previous = {signum: signal.signal(signum, lambda *_: hold.ended.set())
                    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}  # fmt: skip
        try:
            while not hold.ended.wait(0.1):
                pass
        except KeyboardInterrupt:
            hold.ended.set()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        if hold.reply.get("ok"):
            print("edge-run arm: ended; the car disarms", flush=True)
            return 0
        print(f"edge-run arm: {hold.reply.get('message', '')} ({hold.reply.get('state', '')})", flush=True)
        return 1


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("arm", "stop", "status"):
        parser = argparse.ArgumentParser(
            prog=f"edge-run {argv[0]}", description="talk to the running edge-run"
        )
        parser.add_argument("request", choices=("arm", "stop", "status"))
        parser.add_argument("--config", help="the running edge-run's TOML file (for safety.control_socket)")
        parser.add_argument("--socket", help="its control socket (default: see safety.control_socket)")
        parser.add_argument(
            "--vesc", action="store_true", help="with stop: write it to the VESC port (edge-run is gone)"
        )
        parser.add_argument("--port", help="with stop --vesc: the VESC port (overrides vesc.port)")
        try:
            arguments = parser.parse_args(argv)
            if arguments.vesc:
                if arguments.request != "stop":
                    parser.error("--vesc goes with stop only")
                return stop_vesc(arguments)
            return control(arguments)
        except RuntimeFault as error:
            print(f"edge-run: error: {error}", file=sys.stderr, flush=True)
            return error.exit_code
    faulthandler.enable(sys.__stderr__)  # a crash in native code leaves a traceback in the journal
    args = build_parser().parse_args(argv)
    if args.version:
        from runtime.versions import versions

        print("\n".join(f"{name} {version}" for name, version in versions().items()))
        return 0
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
        "dashboard.address": args.dashboard,
    }
    try:
        config = load_config(args.config, overrides)
        if config.camera.source == "sim" and args.duty is None:
            config = load_config(args.config, {**overrides, "speed.duty": trained_duty(config)})
        return run(config, args.max_steps, port_given=args.port is not None)
    except RuntimeFault as error:
        print(f"edge-run: error: {error}", file=sys.stderr, flush=True)
        return error.exit_code


if __name__ == "__main__":
    sys.exit(main())
