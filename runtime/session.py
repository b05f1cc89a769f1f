"""One run of the car: a driver, a frame source and the VESC (or a sink), opened in order,
driven by the loop, closed in reverse, each exit leaving the car stopped. `edge-run` (the car,
recordings, dry runs) and the simulator (`edge.sim`, which brings its own source and VESC) both
call `run_session`; nothing here knows which source it was given.
"""

from __future__ import annotations

import gc
import os
import queue
import signal
import sys
import threading
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.arming import Arming
from runtime.config import CAPS, RunConfig
from runtime.control import Control, ControlServer, socket_path
from runtime.cpu_latency import PM_QOS, cores_held_awake
from runtime.errors import ConfigError
from runtime.frames import Driver, FrameSource
from runtime.inference import OnnxPolicy
from runtime.loop import DriveLoop, LoopOptions, LoopResult, StopRequest, say_now
from runtime.systemd import Notifier
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc, check_vesc_timeout

CPU_LATENCY_FILE = PM_QOS  # where the PM QoS request goes (tests point it elsewhere)

# Every signal that would otherwise end the process without a word to the VESC stops the car
# from the handler and ends the loop, like SIGTERM. (SIGKILL, SIGSTOP and crashes in native
# code cannot be handled here: the guard process covers those.)
STOP_SIGNALS = (
    signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGABRT,
    signal.SIGUSR1, signal.SIGUSR2, signal.SIGALRM, signal.SIGPIPE,
)  # fmt: skip
REQUESTED_STOPS = ("SIGINT", "SIGTERM")  # a person or the service manager asked: exit 0
NON_REALTIME_STALE_MS = 5000  # watchdog and guard for sources played frame by frame (see below)


def warn_now(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


@dataclass
class SessionOutcome:
    result: LoopResult
    telemetry: np.ndarray  # the last rows of telemetry (up to the ring buffer's size)
    final_stop_delivered: bool = True


def is_virtual_vesc(port: str | None) -> bool:
    """A virtual VESC made by this process or the one that started it (the simulator's, the
    benchmarks', the tests'): a pseudo-terminal whose other end, /dev/ptmx, one of the two holds.
    Not any pseudo-terminal: a real VESC bridged onto one (socat, ser2net, a Bluetooth serial
    daemon) is a car, and its pty's other end is held by that bridge."""
    if port is None:
        return False
    name = os.path.realpath(port)
    if not name.startswith("/dev/pts/"):
        return False
    index = name.rsplit("/", 1)[1]
    for pid in (os.getpid(), os.getppid()):
        try:
            descriptors = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in descriptors:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") != "/dev/ptmx":
                    continue
                with open(f"/proc/{pid}/fdinfo/{fd}") as info:
                    if f"tty-index:\t{index}\n" in info.read():
                        return True
            except OSError:
                continue  # closed meanwhile, or not ours to read
    return False


def open_driver(config: RunConfig):
    """(driver, the frame spec the source must deliver, the person's gamepad or None): the model
    (`model.path`), with the gamepad (`teleop.device`) as its dead-man when one is given; or,
    with a gamepad and no model, the person drives."""
    from edge.preprocess import FrameSpec

    gamepad = None
    if config.teleop.device:
        from runtime.gamepad import Gamepad, HumanDriver

        gamepad = Gamepad(config.teleop, config.steering.limits_rad)
        if not config.model.path:
            return HumanDriver(gamepad), FrameSpec(), gamepad
    if not config.model.path:
        raise ConfigError("model.path: give the exported model (--model model.onnx), or --teleop DEVICE")
    policy = OnnxPolicy(config.model.path, threads=config.model.threads, spinning=config.model.spinning)
    return policy, policy.metadata.frame, gamepad


@contextmanager
def stop_on_signals(stop: StopRequest, vesc: Vesc):
    """Each of STOP_SIGNALS stops the car and ends the loop; the previous handlers come back
    on exit. A handler runs on the main thread between two bytecodes, possibly halfway through
    a command being written: it refuses all further motion at once and wakes a thread that
    sends the stop as soon as that write is done, so no command it interrupted can follow the
    stop on the wire."""
    pending: queue.SimpleQueue = queue.SimpleQueue()  # reentrant: safe to put from a handler

    def send_stops():
        while (reason := pending.get()) is not None:
            vesc.stop(reason)

    def handle(signum, _frame):
        reason = f"signal {signal.Signals(signum).name}"
        vesc.refuse_motion()
        stop.set(reason)
        pending.put(reason)

    sender = threading.Thread(target=send_stops, name="signal-stop", daemon=True)
    sender.start()
    previous = {signum: signal.signal(signum, handle) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        pending.put(None)
        sender.join(timeout=1.0)


def run_session(
    config: RunConfig,
    driver: Driver,
    source: FrameSource,
    port: str | None,
    gamepad=None,
    max_steps: int | None = None,
    say=say_now,
    warn=warn_now,
    notice: str = "",
) -> SessionOutcome:
    """Opens the driver and the source, refuses a source the driver cannot use before the VESC
    is opened, opens the VESC on `port` (None: a sink that only records the commands), the
    control channel, telemetry and recording, and runs the loop; `notice` is said (on stderr)
    once the VESC is open. Raises the RuntimeFaults edge-run reports; whatever happens, the car
    is stopped before this returns."""
    stop = StopRequest()
    safety = config.safety
    telemetry = Telemetry(config.output.telemetry or None)
    opened: Vesc | None = None
    try:
        with ExitStack() as stack:
            for part in (driver, gamepad, source):
                if part is not None:
                    stack.enter_context(part)
            driver.check_source(source.info)  # refuse before the VESC is even opened
            practice = port is None or is_virtual_vesc(port)  # no VESC, or a virtual one
            _refuse_unsafe_settings(safety, port, practice, warn)
            stale_ms = _stale_ms(practice, source.info, safety)
            vesc = opened = stack.enter_context(_vesc(config, port, stale_ms))
            if notice:
                warn(notice)
            if port is not None:
                check_vesc_timeout(vesc, say, warn, safety.beyond_caps.get("vesc_timeout", ""))
            stack.enter_context(stop_on_signals(stop, vesc))
            arming, control = _arming(safety, vesc, gamepad is not None, stack)
            control.drop_s = config.output.drop_last_s
            stack.enter_context(telemetry)
            recorder = control.recorder = _recorder(config, driver, source, stack, say)
            preview = _open_dashboard(config, control, telemetry, (driver, gamepad, source), say, stack)
            info = source.info
            say(f"edge-run: {_who(config, driver, gamepad)} on {info.name} {info.width}x{info.height}"
                f"@{info.fps:g}, {vesc.description}")  # fmt: skip
            say(f"edge-run: {arming.status}")
            notifier = Notifier()
            stack.callback(notifier.close)
            _hold_cores_awake(config, stack, say)
            options = LoopOptions(
                recorder=recorder, gamepad=gamepad, notifier=notifier if notifier.active else None,
                preview=preview, stale_ms=stale_ms, steering_limits_rad=binding_limits(config, driver, say),
            )  # fmt: skip
            loop = DriveLoop(source, driver, vesc, config, arming, telemetry, stop, options, print_fn=say)
            notifier.ready(arming.status)
            _freeze_what_was_loaded()
            result = loop.run(max_steps)
    finally:
        if opened is not None and not opened.final_stop_delivered:
            warn(f"edge-run: error: the final stop did not reach {opened.description}; the motor is held "
                 "only by the VESC's own timeout")  # fmt: skip
    return SessionOutcome(result, telemetry.recent(len(telemetry.rows)).copy(), vesc.final_stop_delivered)


def _freeze_what_was_loaded() -> None:
    """What was loaded lives for the whole run: out of the collector's sight (no pauses for it)."""
    gc.collect()
    gc.freeze()


def _hold_cores_awake(config: RunConfig, stack: ExitStack, say) -> None:
    """model.hold_cores_awake: the PM QoS request for the whole drive, released as the run ends
    (the kernel releases it too if the process dies); said when this process may not make it."""
    if config.model.hold_cores_awake and not stack.enter_context(cores_held_awake(0, CPU_LATENCY_FILE)):
        say(f"edge-run: cores not held out of deep idle (cannot write {CPU_LATENCY_FILE}: run as root, "
            "or set model.hold_cores_awake = false to silence this)")  # fmt: skip


def binding_limits(config: RunConfig, driver, say) -> tuple[float, float]:
    """The steering range the loop holds every command to: the driver's (a model's metadata)
    within the car's own (its servo calibration, `steering.limits_rad`); said when the car's
    binds, so that nobody takes a model's ±0.4 rad for what this car turns."""
    car, wanted = config.steering.limits_rad, tuple(driver.steering_limits_rad)
    binding = (max(car[0], wanted[0]), min(car[1], wanted[1]))
    if binding != wanted:
        say(f"edge-run: steering held to {binding[0]:+.3f} … {binding[1]:+.3f} rad, the car's servo range "
            f"(steering.servo_*); {driver.name} may ask {wanted[0]:+.3f} … {wanted[1]:+.3f}")  # fmt: skip
    return binding


def _arming(safety, vesc: Vesc, deadman: bool, stack: ExitStack) -> tuple[Arming, Control]:
    """Who lets the car move, and the control channel a person arms and stops it through."""
    arming = Arming.of(safety, deadman)
    control = Control(arming, vesc)
    if safety.require_arm:
        stack.enter_context(ControlServer(socket_path(safety.control_socket), control))
    return arming, control


def _stale_ms(practice: bool, info, safety) -> float:
    """The watchdog's limit. A source played frame by frame (a recording, the simulator in
    lockstep) is not bound to the wall clock: a frame slow to render or decode is not a hung
    loop, and a stop there would reach the simulated car. Never so for a real VESC."""
    return NON_REALTIME_STALE_MS if practice and not info.realtime else safety.stale_ms


def _vesc(config: RunConfig, port: str | None, stale_ms: float) -> Vesc:
    """The VESC on `port` (None: the sink), watched by the guard when safety.guard says so."""
    return Vesc(
        port, config.steering, config.speed, config.vesc.baud,
        guard_stale_ms=stale_ms if config.safety.guard and port is not None else None,
        values_hz=config.vesc.values_hz, min_voltage=config.vesc.min_voltage,
        values_stale_ms=config.vesc.values_stale_ms if config.vesc.values_hz else 0,
        safe_timeout=port is not None and "vesc_timeout" not in config.safety.beyond_caps,
    )  # fmt: skip


def _refuse_unsafe_settings(safety, port: str | None, practice: bool, warn) -> None:
    """On a real port (not `practice`), the settings that are for practice only are refused
    with what to do. Settings past the caps are announced."""
    if not safety.require_arm and not practice:
        raise ConfigError(
            f"safety.require_arm = false is for the simulator and benchmarks only; a VESC on "
            f"{port} moves only when a person arms it"
        )
    if not safety.guard and not practice:
        raise ConfigError(
            f"safety.guard = false is for the simulator and benchmarks only; a VESC on {port} "
            "is driven only with the guard process watching edge-run"
        )
    for name, reason in safety.beyond_caps.items():
        warn(f"edge-run: WARNING: past the caps of docs/car.md: {CAPS[name]} ({reason})")


def _open_dashboard(config: RunConfig, control, telemetry, parts: tuple, say, stack: ExitStack):
    """The dashboard (when dashboard.address is set), its lifetime the run's (`stack`); returns
    the preview the loop feeds, or None. `parts`: the driver, the gamepad and the source."""
    if not config.dashboard.address:
        return None
    from runtime.dashboard import Dashboard, Preview

    preview, about = Preview(), _about(config, *parts)
    settings = config.dashboard
    control_path = socket_path(config.safety.control_socket)
    token_file = control_path.with_name(f"{control_path.stem}.dashboard-token")
    stack.enter_context(
        Dashboard(settings.address, control, telemetry, preview, about, settings.token,
                  tuple(settings.arm_from), say, token_file, settings.tls)
    )  # fmt: skip
    return preview


def _about(config: RunConfig, driver, gamepad, source: FrameSource) -> dict:
    """What the dashboard shows of the run: the driver, the source, the model's metadata."""
    info = source.info
    about = {
        "driver": _who(config, driver, gamepad),
        "source": f"{info.name} {info.width}x{info.height}@{info.fps:g}",
    }
    if isinstance(driver, OnnxPolicy):
        meta = driver.metadata
        about.update(
            model=str(driver.path.name), architecture=meta.architecture, normalization=meta.normalization,
            precision=meta.precision, steering_limits_rad=str(meta.steering_limits_rad),
            exported_by=f"edge-drive {meta.package_version}", checkpoint=meta.checkpoint_sha256[:12],
        )  # fmt: skip
    return about


def _who(config: RunConfig, driver, gamepad) -> str:
    if gamepad is None:
        return driver.name
    if isinstance(driver, OnnxPolicy):
        return f"{driver.name} (dead-man on {config.teleop.device})"
    return f"teleop {config.teleop.device}"


def _recorder(config: RunConfig, driver, source: FrameSource, stack: ExitStack, say):
    if not config.output.record:
        return None
    from runtime.record import EpisodeRecorder

    human = not isinstance(driver, OnnxPolicy)
    extra = {} if human else {"model": str(driver.path), "architecture": driver.metadata.architecture}
    extra["steering_limits_rad"] = list(config.steering.limits_rad)  # this car's, for the model trained on it
    recorder = EpisodeRecorder(
        Path(config.output.record), source.info, driver="human" if human else "model", extra=extra
    )
    stack.callback(lambda: say(recorder.integrity_line()))
    return stack.enter_context(recorder)
