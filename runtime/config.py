"""edge-run's settings: typed dataclasses loaded from TOML, validated in one place.

Every error names the key, the value and what is allowed. Defaults fit an F1TENTH car.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from edge.steering import (
    F1TENTH_SERVO_GAIN,
    F1TENTH_SERVO_MAX,
    F1TENTH_SERVO_MIN,
    F1TENTH_SERVO_OFFSET,
    steering_range,
)
from runtime.errors import ConfigError


@dataclass
class ModelSettings:
    path: str = ""
    threads: int = 2  # onnxruntime intra-op threads (see runtime.inference.session_options)
    spinning: bool = False  # its workers spin between steps; `edge-bench --tune` says if that pays here
    hold_cores_awake: bool = True  # a PM QoS request while driving: no deep idle (runtime.cpu_latency)


@dataclass
class CameraSettings:
    source: str = "realsense"  # realsense | bag | synthetic | sim
    bag: str = ""  # recording to replay when source = "bag" (.bag or .db3)
    fps: int = 30
    serial: str = ""  # RealSense serial number; empty = the first camera found
    timeout_ms: int = 100  # no fresh frameset for this long = a stall: stop the car
    # A frame older than this (from its own timestamp: exposure, or arrival) is not acted on; only
    # such frames for timeout_ms is a stall. A D435's color frame is ~60-70 ms old when it arrives.
    max_frame_age_ms: int = 100


@dataclass
class VescSettings:
    port: str = "/dev/sensors/vesc"
    baud: int = 115200
    values_hz: float = 5.0  # COMM_GET_VALUES requests a second (voltage, faults, ERPM); 0 = off
    # Values older than this stop the car: a VESC that stopped answering (or a line too noisy to
    # read) leaves its faults and the battery unwatched. At least two request periods.
    values_stale_ms: int = 1000
    min_voltage: float = 0.0  # stop the car below this battery voltage (e.g. 9.9 for 3S); 0 = off


@dataclass
class SteeringSettings:
    # F1TENTH mapping: servo = gain · angle + offset, clamped (edge.steering).
    servo_gain: float = F1TENTH_SERVO_GAIN
    servo_offset: float = F1TENTH_SERVO_OFFSET
    servo_min: float = F1TENTH_SERVO_MIN
    servo_max: float = F1TENTH_SERVO_MAX
    max_rate_rad_s: float = 0.0  # 0 = no steering rate limit

    def servo_for(self, steering_rad: float) -> float:
        """The servo position for a steering angle: gain · angle + offset, clamped."""
        return min(max(self.servo_gain * steering_rad + self.servo_offset, self.servo_min), self.servo_max)

    def angle_for(self, servo: float) -> float:
        """The steering angle a servo position stands for (inverse of the unclamped mapping);
        for recorded servo commands, e.g. a ROS bag's vesc_driver topic."""
        return (servo - self.servo_offset) / self.servo_gain

    @property
    def neutral_servo(self) -> float:
        return self.servo_for(0.0)

    @property
    def limits_rad(self) -> tuple[float, float]:
        """The steering range of this car: the angles its servo range reaches (the one owner of
        it; with the F1TENTH mapping −0.263 … +0.313 rad)."""
        return steering_range(self.servo_gain, self.servo_offset, self.servo_min, self.servo_max)


@dataclass
class SpeedSettings:
    mode: str = "duty"  # duty | erpm
    duty: float = 0.05
    speed_m_s: float = 0.5
    erpm_per_m_s: float = 4614.0
    allow_reverse: bool = False  # negative duty or speed
    stop: str = "coast"  # coast (zero duty) | brake (zero duty, then a brake current)
    brake_current_a: float = 2.0

    def command(self, throttle: float = 1.0) -> tuple[float, float]:
        """(duty, ERPM) at `throttle` in [0, 1] of this speed: one of them zero, by `mode`."""
        duty = self.duty * throttle if self.mode == "duty" else 0.0
        erpm = self.speed_m_s * self.erpm_per_m_s * throttle if self.mode == "erpm" else 0.0
        return duty, erpm


@dataclass
class SafetySettings:
    stale_ms: int = 100  # watchdog and guard: no fresh command for this long = stop
    arm_frames: int = 5  # valid steps (a fresh model state) before the car may move
    require_arm: bool = True  # a person arms (dead-man or edge-run arm); false: the simulator, benchmarks
    # A person's ARM (edge-run arm, the dashboard) is a lease its holder renews: this long without
    # a renewal (a phone off the Wi-Fi, a closed terminal) disarms the car.
    arm_lease_ms: int = 500
    max_duty: float = 0.2  # speed.duty above this is refused
    max_speed_m_s: float = 3.0  # speed.speed_m_s above this is refused
    guard: bool = True  # the guard process that stops the car when edge-run dies or freezes
    # The caps of docs/car.md this car goes past, each named with its reason (CAPS), e.g.
    # { max_duty = "a 1/8 car on carpet" }; empty = every cap holds. Said at every start.
    beyond_caps: dict = field(default_factory=dict)
    control_socket: str = ""  # edge-run arm / stop / status; empty = see runtime.control.socket_path


@dataclass
class TeleopSettings:
    """A human driver on a gamepad or wheel instead of the model (for recording drives)."""

    device: str = ""  # /dev/input/eventN; empty = the model drives
    steering_axis: str = "ABS_X"  # left stick, or the wheel
    throttle_axis: str = "ABS_RZ"  # right trigger: fraction of the configured speed
    deadman_button: str = "BTN_TR"  # right shoulder: hold to drive
    invert_steering: bool = True  # stick right (positive) = steer right (negative angle)
    stale_ms: int = 150  # no event (not even a SYN report) for this long: the person is gone; 0 = off
    override_button: str = "BTN_TL"  # left shoulder: the person takes steering and throttle
    override_deadzone: float = 0.15  # the stick moved further than this (of full travel) overrides too
    drop_button: str = "BTN_WEST"  # a bad take: the last output.drop_last_s of the recording left out


@dataclass
class DashboardSettings:
    """The web page of runtime.dashboard (edge-run --dashboard [HOST:]PORT)."""

    address: str = ""  # [HOST:]PORT to serve it on (HOST defaults to 127.0.0.1); empty = no dashboard
    token: str = ""  # ARM from the page needs it; empty = a one-time token, replaced at each ARM
    arm_from: list = field(default_factory=lambda: ["127.0.0.0/8", "::1/128"])  # networks ARM may come from
    tls_cert: str = ""  # PEM certificate: serve the page over HTTPS (with tls_key); empty = plain HTTP
    tls_key: str = ""  # the certificate's private key (PEM, unencrypted)

    @property
    def tls(self) -> tuple[str, str] | None:
        return (self.tls_cert, self.tls_key) if self.tls_cert else None


@dataclass
class OutputSettings:
    telemetry: str = ""  # per-step log file; empty = none
    summary_s: float = 1.0  # stdout summary period; 0 = none
    record: str = ""  # directory for recorded episodes; empty = none
    drop_last_s: float = 5.0  # a bad take: what the drop button (gamepad, dashboard) leaves out of datasets


@dataclass
class RunConfig:
    model: ModelSettings = field(default_factory=ModelSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    vesc: VescSettings = field(default_factory=VescSettings)
    steering: SteeringSettings = field(default_factory=SteeringSettings)
    speed: SpeedSettings = field(default_factory=SpeedSettings)
    safety: SafetySettings = field(default_factory=SafetySettings)
    teleop: TeleopSettings = field(default_factory=TeleopSettings)
    # [sim]: the simulator's own settings (camera.source = "sim"), carried unread here;
    # edge.sim.settings gives them their meaning and checks them when the simulator starts.
    sim: dict = field(default_factory=dict)
    dashboard: DashboardSettings = field(default_factory=DashboardSettings)
    output: OutputSettings = field(default_factory=OutputSettings)

    def validate(self) -> RunConfig:
        self._validate_devices()
        self._validate_motion()
        self._validate_arming_and_outputs()
        return self

    def _validate_devices(self) -> None:
        """The camera, the model's threads, the VESC's link."""
        camera = self.camera
        check_choice("camera.source", camera.source, ("realsense", "bag", "synthetic", "sim"))
        check_choice("camera.fps", camera.fps, (6, 15, 30, 60, 90))
        frame_ms = 1000.0 / camera.fps
        check_range("camera.timeout_ms", camera.timeout_ms, max(10, frame_ms), 5000)
        check_range("camera.max_frame_age_ms", camera.max_frame_age_ms, 20, 2000)
        if camera.source == "bag" and not camera.bag:
            raise ConfigError("camera.bag: give the recording to replay when camera.source = 'bag'")
        check_range("model.threads", self.model.threads, 1, 16)
        check_range("vesc.baud", self.vesc.baud, 9600, 4_000_000)
        vesc = self.vesc
        check_range("vesc.values_hz", vesc.values_hz, 0.0, 50.0)
        if vesc.values_hz:
            check_range("vesc.values_stale_ms", vesc.values_stale_ms, max(100, 2000 / vesc.values_hz), 10_000,
                        "vesc.values_hz: at least two of its periods")  # fmt: skip
        check_range("vesc.min_voltage", vesc.min_voltage, 0.0, 100.0)
        if vesc.min_voltage and not vesc.values_hz:
            raise ConfigError(
                f"vesc.min_voltage = {vesc.min_voltage:g} needs the VESC's values, but vesc.values_hz = 0 "
                "never asks for them: set vesc.values_hz (e.g. 5) or vesc.min_voltage = 0"
            )

    def _validate_motion(self) -> None:
        """Steering, speed and their caps: past a cap only with a reason (safety.beyond_caps)."""
        speed, safety, steering = self.speed, self.safety, self.steering
        frame_ms = 1000.0 / self.camera.fps
        check_range("steering.servo_min", steering.servo_min, 0.0, 1.0)
        check_range("steering.servo_max", steering.servo_max, steering.servo_min, 1.0)
        check_range("steering.servo_gain", steering.servo_gain, -10.0, 10.0)
        if steering.servo_gain == 0:
            raise ConfigError("steering.servo_gain = 0 would never steer; allowed -10.0 … 10.0 but not 0")
        check_range("steering.servo_offset", steering.servo_offset, steering.servo_min, steering.servo_max)
        check_range("steering.max_rate_rad_s", steering.max_rate_rad_s, 0.0, 100.0)
        self._validate_caps()
        _capped("safety.max_duty", safety.max_duty, 0.0, CAP_DUTY, 1.0, "max_duty", safety.beyond_caps)
        _capped("safety.max_speed_m_s", safety.max_speed_m_s, 0.0, CAP_SPEED_M_S, 20.0, "max_speed_m_s",
                safety.beyond_caps)  # fmt: skip
        low, high = CAP_ERPM_PER_M_S
        if "erpm_per_m_s" in safety.beyond_caps:
            low, high = 1.0, 100_000.0
        check_range("speed.erpm_per_m_s", speed.erpm_per_m_s, low, high, _caps("erpm_per_m_s"))
        check_choice("speed.mode", speed.mode, ("duty", "erpm"))
        check_choice("speed.stop", speed.stop, ("coast", "brake"))
        low_duty, low_speed = (-safety.max_duty, -safety.max_speed_m_s) if speed.allow_reverse else (0.0, 0.0)
        check_range("speed.duty", speed.duty, low_duty, safety.max_duty,
                    "safety.max_duty and speed.allow_reverse")  # fmt: skip
        check_range("speed.speed_m_s", speed.speed_m_s, low_speed, safety.max_speed_m_s,
                    "safety.max_speed_m_s and speed.allow_reverse")  # fmt: skip
        # The ERPM it may command, whatever the split between speed and gearing factor.
        _capped("speed.speed_m_s × speed.erpm_per_m_s (ERPM)", abs(speed.speed_m_s) * speed.erpm_per_m_s, 0.0,
                CAP_ERPM, 2_000_000.0, "max_erpm", safety.beyond_caps)  # fmt: skip
        check_range("speed.brake_current_a", speed.brake_current_a, 0.0, 50.0)
        # Above the F1TENTH mux's 0.2 s the watchdog would act later than the mux does; below a
        # frame period it would stop the car between two frames.
        check_range("safety.stale_ms", safety.stale_ms, max(20, frame_ms), 200)

    def _validate_arming_and_outputs(self) -> None:
        """Arming, summaries, the human driver, the dashboard."""
        safety, frame_ms = self.safety, 1000.0 / self.camera.fps
        check_range("safety.arm_frames", safety.arm_frames, 1, 1000)
        check_range("safety.arm_lease_ms", safety.arm_lease_ms, max(200, 2 * frame_ms), 500,
                    "the F1TENTH mux's 0.2 s, at least two frames")  # fmt: skip
        check_range("output.summary_s", self.output.summary_s, 0.0, 3600.0)
        check_range("output.drop_last_s", self.output.drop_last_s, 0.1, 600.0)
        if "teleop_stale_ms" in safety.beyond_caps:
            if self.teleop.stale_ms:
                check_range("teleop.stale_ms", self.teleop.stale_ms, max(30, frame_ms), 5000)
        else:
            check_range("teleop.stale_ms", self.teleop.stale_ms, max(30, frame_ms), CAP_TELEOP_STALE_MS,
                        _caps("teleop_stale_ms"))  # fmt: skip
        check_range("teleop.override_deadzone", self.teleop.override_deadzone, 0.0, 1.0)
        self._validate_dashboard()

    def _validate_caps(self) -> None:
        lifted = self.safety.beyond_caps
        unknown = sorted(set(lifted) - set(CAPS))
        if unknown:
            raise ConfigError(
                f"safety.beyond_caps: no cap named {', '.join(unknown)}; the caps are "
                + "; ".join(f"{name} ({what})" for name, what in CAPS.items())
            )
        for name, reason in lifted.items():
            if not isinstance(reason, str) or not reason.strip():
                raise ConfigError(f"safety.beyond_caps.{name}: say why this car goes past it (text)")

    def _validate_dashboard(self) -> None:
        dashboard = self.dashboard
        for network in dashboard.arm_from:
            try:
                ipaddress.ip_network(network, strict=False)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"dashboard.arm_from: {network!r} is not a network; write e.g. '192.168.1.0/24'"
                ) from None
        if bool(dashboard.tls_cert) != bool(dashboard.tls_key):
            raise ConfigError("dashboard.tls_cert and dashboard.tls_key go together: give both or neither")
        remote = [n for n in dashboard.arm_from if not ipaddress.ip_network(n, strict=False).is_loopback]
        if remote and not dashboard.tls:
            raise ConfigError(
                f"dashboard.arm_from = {remote} reaches beyond this computer, but the page is plain HTTP: "
                "ARM tokens would cross the network in clear; serve HTTPS (dashboard.tls_cert, tls_key: "
                "docs/car.md) or keep arm_from to this computer"
            )
        if not dashboard.address:
            return
        host, _ = parse_address(dashboard.address)
        if not dashboard.token:
            return
        if len(dashboard.token) < MIN_TOKEN_CHARS:
            raise ConfigError(
                f"dashboard.token: at least {MIN_TOKEN_CHARS} characters (a fixed token is a password), "
                "or leave it empty for a one-time token"
            )
        if not dashboard.tls and not _loopback(host):
            raise ConfigError(
                f"dashboard.token is fixed and the page on {host} is plain HTTP: anyone on that network "
                "could read it and arm the car later; serve HTTPS (dashboard.tls_cert, tls_key: "
                "docs/car.md) or leave the token empty for a one-time token"
            )


def _loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_address(text: str) -> tuple[str, int]:
    """`PORT` or `HOST:PORT` (IPv6 in brackets) → (host, port); the host defaults to 127.0.0.1,
    port 0 is any free one."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    number = int(port) if port.isdigit() else -1
    if not 0 <= number < 65536:
        raise ConfigError(f"dashboard.address = {text!r}: give PORT or HOST:PORT, e.g. 8080 or 0.0.0.0:8080")
    return host, number


def load_config(path: str | Path | None = None, overrides: dict[str, object] | None = None) -> RunConfig:
    """Reads a TOML file (or the defaults), applies `{"section.key": value}` overrides, validates."""
    config = RunConfig()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file")
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
            raise ConfigError(f"{path}: not valid TOML: {error}") from None
        for section, values in data.items():
            if not isinstance(values, dict):
                raise ConfigError(f"{path}: '{section}' must be a [section] of settings")
            for key, value in values.items():
                _set(config, f"{section}.{key}", value)
    for dotted, value in (overrides or {}).items():
        if value is not None:
            _set(config, dotted, value)
    return config.validate()


def stop_settings(path: str | Path | None, port: str | None = None) -> tuple[RunConfig, list[str]]:
    """What the final stop needs (the VESC's port and baud rate, the servo mapping, how to stop),
    read from a config that may be broken (edited while driving into something `load_config`
    refuses, or not TOML at all): every value that is missing, of the wrong type or out of its
    range is the default's, and said. The stop must go out whatever else the file says."""
    config, problems = RunConfig(), []
    data: dict = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
            problems.append(f"{path} unreadable ({error}): the default port and servo")
    for dotted, allowed in (
        ("vesc.port", lambda v: isinstance(v, str) and bool(v)),
        ("vesc.baud", lambda v: type(v) is int and 9600 <= v <= 4_000_000),
        ("steering.servo_gain", lambda v: _number(v) and v != 0),
        ("steering.servo_offset", lambda v: _number(v) and 0 <= v <= 1),
        ("steering.servo_min", lambda v: _number(v) and 0 <= v <= 1),
        ("steering.servo_max", lambda v: _number(v) and 0 <= v <= 1),
        ("speed.stop", lambda v: v in ("coast", "brake")),
        ("speed.brake_current_a", lambda v: _number(v) and 0 <= v <= 50),
    ):
        section, key = dotted.split(".")
        values = data.get(section, {})
        if not isinstance(values, dict) or key not in values:
            continue
        if allowed(values[key]):
            setattr(getattr(config, section), key, values[key])
        else:
            default = getattr(getattr(config, section), key)
            problems.append(f"{dotted} = {values[key]!r} is not usable: the default, {default!r}")
    steering = config.steering
    if not steering.servo_min <= steering.servo_offset <= steering.servo_max:
        problems.append("steering: servo_offset outside servo_min … servo_max: the default mapping")
        config.steering = SteeringSettings()
    if port:
        config.vesc.port = port
    return config, problems


def _number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


# Settings that were and what took their place, for configs written before.
RETIRED = {
    "teleop.max_steering_rad": "the stick's full travel is the car's steering range (steering.servo_*)",
}


def _set(config: RunConfig, dotted: str, value: object) -> None:
    section_name, _, key = dotted.partition(".")
    sections = {f.name for f in dataclasses.fields(config)}
    if section_name not in sections:
        raise ConfigError(
            f"unknown config section [{section_name}]; sections are {', '.join(sorted(sections))}"
        )
    if dotted in RETIRED:
        raise ConfigError(f"{dotted} is gone: {RETIRED[dotted]}; remove it from the config")
    if dotted == "safety.beyond_caps" and isinstance(value, str):
        raise ConfigError(
            "safety.beyond_caps names each cap it lifts with its reason, e.g. "
            '{ max_duty = "a 1/8 car on a race track, marshals at the fence" }; caps: ' + ", ".join(CAPS)
        )
    section = getattr(config, section_name)
    if isinstance(section, dict):  # a table another layer reads (and checks): [sim]
        section[key] = value
        return
    set_setting(section, dotted, value)


def set_setting(section, dotted: str, value: object) -> None:
    """`section.key = value` (`dotted` is "section.key", for messages), of the default's type."""
    key = dotted.partition(".")[2]
    known = {f.name: f for f in dataclasses.fields(section)}
    if key not in known:
        section_name = dotted.partition(".")[0]
        raise ConfigError(f"unknown config key {dotted}; [{section_name}] has {', '.join(known)}")
    expected = type(getattr(section, key))
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not expected:
        raise ConfigError(f"{dotted} = {value!r}: expected a {expected.__name__}")
    setattr(section, key, value)


# The caps (docs/car.md, "Limits"): a 1/10-scale car indoors. Past one only with its name and a
# reason in safety.beyond_caps (CAPS).
CAP_DUTY = 0.35  # F1TENTH's Traxxas/VESC cars pass 5 m/s above it
CAP_SPEED_M_S = 3.0
# F1TENTH: 4614; other gearings and motors within ~2×. A factor outside (a typo: 100,000) would
# turn max_speed_m_s into any speed; inside, edge-calibrate's measurement is what it is.
CAP_ERPM_PER_M_S = (1000.0, 10_000.0)
CAP_ERPM = 14_000.0  # 3 m/s on an F1TENTH car (4,614 ERPM per m/s), whatever the factor says
MIN_TOKEN_CHARS = 12  # a fixed dashboard.token: 5 guesses a minute leave it unguessable
CAP_TELEOP_STALE_MS = 300  # a gamepad that says nothing for longer has lost its person


CAPS = {
    "max_duty": f"safety.max_duty above {CAP_DUTY}",
    "max_speed_m_s": f"safety.max_speed_m_s above {CAP_SPEED_M_S} m/s",
    "erpm_per_m_s": "speed.erpm_per_m_s outside 1,000 … 10,000",
    "max_erpm": f"more than {CAP_ERPM:,.0f} ERPM (speed.speed_m_s × speed.erpm_per_m_s)",
    "teleop_stale_ms": f"teleop.stale_ms above {CAP_TELEOP_STALE_MS} ms, or 0 (off)",
    "vesc_timeout": "a VESC timeout that is not confirmed, 0 (never) or over 250 ms",
}


def _caps(name: str) -> str:
    return f'the caps of docs/car.md; past this one only with safety.beyond_caps.{name} = "why"'


def _capped(key: str, value: float, low: float, cap: float, wide: float, name: str, lifted: dict) -> None:
    """`value` within [low, cap], or [low, wide] where safety.beyond_caps lifts cap `name`."""
    if name in lifted:
        check_range(key, value, low, wide)
    else:
        check_range(key, value, low, cap, _caps(name))


def check_range(key: str, value: float, low: float, high: float, limits: str = "") -> None:
    if not (low <= value <= high) or (isinstance(value, float) and not math.isfinite(value)):
        set_by = f" (set by {limits})" if limits else ""
        raise ConfigError(f"{key} = {value!r} is out of range; allowed {low:.4g} … {high:.4g}{set_by}")


def check_choice(key: str, value, allowed: tuple) -> None:
    if value not in allowed:
        raise ConfigError(f"{key} = {value!r} is not allowed; choose one of {', '.join(map(str, allowed))}")
