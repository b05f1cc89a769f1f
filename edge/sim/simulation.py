"""The simulator as runtime devices: a camera source and a VESC on a pseudo-terminal.

The simulated car is driven through the exact loop, model and serial encoding used on the car
(`runtime.session.run_session`): the virtual VESC decodes the real bytes and turns servo and
duty into commands for the simulated car. The simulation runs in lockstep with the camera rate
in simulated time: each frame waits for the loop's command on the previous one, so results do
not depend on how fast the host renders.
"""

from __future__ import annotations

import math
import threading
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.sim.camera_model import CameraModel
from edge.sim.car import Car, CarParameters
from edge.sim.expert import Takeover
from edge.sim.progress import Progress, start_state
from edge.sim.track import Track
from edge.sim.world import World
from runtime.config import SpeedSettings, SteeringSettings
from runtime.errors import SourceEnded
from runtime.frames import Frameset, SourceInfo
from runtime.pty_vesc import PtyVesc
from runtime.vesc_protocol import SetDuty, SetRpm, SetServo, Values

COMMAND_WAIT_S = 5.0  # wall-clock wait for the loop's command before the next frame (seconds, loaded)


@dataclass
class SimReport:
    track: str
    laps: float = 0.0
    crashed: bool = False
    crash_position: tuple[float, float] | None = None
    crash_fraction: float | None = None  # where along the lap, 0 … 1
    lap_times_s: list[float] = field(default_factory=list)
    frames: int = 0
    steering: list[float] = field(default_factory=list)
    trajectory: list[tuple[float, float]] = field(default_factory=list)
    takeovers: int = 0  # times the expert took the wheel (DAgger: sim.expert_takeover_m)
    expert_frames: int = 0  # frames it held it

    def plot(self, track: Track, path) -> None:
        """The trajectory over the track map, top-down, as a PNG."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        normal = np.stack((-track.tangent[:, 1], track.tangent[:, 0]), axis=1)
        figure, axis = plt.subplots(figsize=(7, 5))
        for side in (1, -1):
            edge = track.centreline + side * track.width_m / 2 * normal
            edge = np.vstack((edge, edge[:1]))
            axis.plot(edge[:, 0], edge[:, 1], color="0.3", linewidth=1.5)
        centre = np.vstack((track.centreline, track.centreline[:1]))
        axis.plot(centre[:, 0], centre[:, 1], color="0.7", linewidth=0.8, linestyle="--")
        if self.trajectory:
            path_xy = np.asarray(self.trajectory)
            axis.plot(path_xy[:, 0], path_xy[:, 1], color="tab:blue", linewidth=1.5, label="car")
        if self.crashed:
            axis.plot(*self.crash_position, marker="x", color="tab:red", markersize=12, mew=3, label="crash")
        axis.set_aspect("equal")
        axis.set_title(self.summary().split(";")[0])
        axis.set_xlabel("x (m)")
        axis.set_ylabel("y (m)")
        axis.legend(loc="best", fontsize=8)
        figure.tight_layout()
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=110)
        plt.close(figure)

    def summary(self) -> str:
        steering = np.asarray(self.steering)
        changes = np.abs(np.diff(steering)) if len(steering) > 1 else np.zeros(1)
        crash = (
            f"crashed at ({self.crash_position[0]:.2f}, {self.crash_position[1]:.2f}) m, "
            f"{100 * self.crash_fraction:.0f}% into the lap"
            if self.crashed
            else "no crash"
        )
        laps = ", ".join(f"{t:.1f} s" for t in self.lap_times_s) or "none complete"
        expert = (f"; the expert took over {self.takeovers}× for {self.expert_frames} of {self.frames} frames"
                  if self.takeovers else "")  # fmt: skip
        return (
            f"sim {self.track}: {self.laps:.2f} laps, {crash}; lap times {laps}; "
            f"mean |Δ steering| {changes.mean():.4f} rad, max {changes.max():.4f} rad "
            f"over {self.frames} frames{expert}"
        )


class Simulation:
    """One car on one track, in simulated time. Entering the context opens the world
    (pybullet) and the virtual VESC; then `source` is the camera (a FrameSource) and `port`
    the VESC's serial port for the runtime, `report` tells laps, crash and lap times, and
    `advance(dt)` moves the car (for drivers outside the runtime loop, such as the LiDAR
    baseline)."""

    def __init__(
        self,
        track: Track,
        camera: CameraModel,
        fps: float = 30.0,
        laps: float = 1.0,
        steering: SteeringSettings | None = None,
        speed: SpeedSettings | None = None,
        car: CarParameters | None = None,
        seed: int = 0,
        camera_noise_variance: float = 0.0,
        delivered_fps: float = 0.0,
        renderer: str = "gl",
        expert_takeover_m: float = 0.0,
    ):
        self.track, self.camera_model, self.fps, self.target_laps = track, camera, fps, laps
        self.renderer = renderer
        self.steering_settings = steering or SteeringSettings()
        self.car = Car(
            start_state(track), car or CarParameters(), self.steering_settings, speed or SpeedSettings()
        )
        self.seed = seed
        self.report = SimReport(track.name)
        # Sensor-like Gaussian noise on the raw RGB pixels (variance in [0, 1] pixel units; the
        # paper's noise at the model's input is edge.input_noise) and frames the car never gets
        # (only `delivered_fps` of the camera's `fps`).
        self.noise_std = float(np.sqrt(camera_noise_variance)) * 255.0
        self.frames_per_delivery = fps / delivered_fps if delivered_fps else 1.0
        self.progress = Progress(track, self.car.state, self.car.parameters.half_width_m)
        # DAgger: the expert labels every frame and takes over past `expert_takeover_m`, through
        # the loop's gamepad (edge.sim.expert.ExpertPad).
        self.expert = None
        if expert_takeover_m:
            self.expert = Takeover(track, expert_takeover_m, self.steering_settings.limits_rad, seed)
        self.source = SimCamera(self)

    def __enter__(self) -> Simulation:
        with ExitStack() as stack:
            self.world = stack.enter_context(
                World(self.track, self.camera_model, seed=self.seed, renderer=self.renderer)
            )
            self.vesc = stack.enter_context(PtyVesc(on_message=self._on_message))
            self._resources = stack.pop_all()
        return self

    def __exit__(self, *exc) -> None:
        self._resources.close()

    @property
    def port(self) -> str:
        return self.vesc.port

    def _on_message(self, message) -> None:
        if isinstance(message, SetServo):
            self.car.command(servo=message.position)
            self.source.commanded.set()  # the loop answers each frame with duty, then servo
        elif isinstance(message, SetDuty):
            self.car.command(duty=message.duty)
        elif isinstance(message, SetRpm):
            self.car.command(erpm=message.erpm)

    def advance(self, dt: float) -> None:
        """Moves the car and the world on by `dt` and updates laps, crash and the report."""
        car, report, progress = self.car, self.report, self.progress
        car.advance(dt)
        self.world.update(car.time_s)
        blocked = self.world.hits_obstacle(car.state.x, car.state.y, car.parameters.half_width_m)
        progress.update(car.state, car.time_s, blocked)
        report.laps, report.lap_times_s = progress.laps, progress.lap_times_s
        report.steering.append(car.state.steering_rad)
        report.trajectory.append((car.state.x, car.state.y))
        # What the virtual VESC reports back: the motor's speed, a charged 3S battery.
        self.vesc.values = Values(
            erpm=car.state.speed_m_s * car.speed_settings.erpm_per_m_s, voltage_in_v=12.0
        )
        if progress.crashed and not report.crashed:
            report.crashed, report.crash_position = True, progress.crash_position
            report.crash_fraction = progress.crash_s / self.track.length_m


class SimCamera:
    """The simulated car's camera as a FrameSource; the Simulation owns the world it renders,
    so entering and leaving it opens and closes nothing."""

    def __init__(self, sim: Simulation):
        self.sim = sim
        self.commanded = threading.Event()
        self._rng = np.random.default_rng(sim.seed + 1)
        self._camera_frames = 0
        self._due = 0.0
        cam = sim.camera_model
        self.info = SourceInfo(
            name=f"simulator ({sim.track.name})",
            width=cam.width,
            height=cam.height,
            fps=sim.fps,
            has_depth=True,
            depth_aligned_to_color=cam.depth_aligned,
            depth_units_m=0.001,
            intrinsics=cam.intrinsics,
            realtime=False,
            **cam.calibration(),
        )

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def reopen(self) -> bool:
        return True

    def read(self, timeout_s: float) -> Frameset:
        sim, report = self.sim, self.sim.report
        if report.frames > 0:
            self.commanded.wait(COMMAND_WAIT_S)  # lockstep: the command for the last frame
            self.commanded.clear()
            # Advance camera frame by camera frame to the next one the car gets.
            self._due += sim.frames_per_delivery
            while self._camera_frames < round(self._due) and not report.crashed:
                sim.advance(1.0 / sim.fps)
                self._camera_frames += 1
        if report.crashed:
            raise SourceEnded(f"crashed after {report.laps:.2f} laps")
        if report.laps >= sim.target_laps:
            raise SourceEnded(f"completed {report.laps:.2f} laps")
        label = math.nan
        if sim.expert is not None:  # its label for the state this frame shows; the wheel, maybe
            was = sim.expert.taking_over
            label = sim.expert.observe(sim.car.state, sim.car.time_s, sim.frames_per_delivery / sim.fps)
            report.takeovers += sim.expert.taking_over and not was
            report.expert_frames += sim.expert.taking_over
        rgb, depth = sim.world.render(sim.car.state)
        if sim.noise_std:
            noisy = rgb + self._rng.normal(0.0, sim.noise_std, rgb.shape)
            rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        report.frames += 1
        # Only a command that comes after this frame answers it: one that came before (the
        # opening stop, a late reply to the last frame) would let the next read run a frame
        # ahead of the loop, by how fast the host happens to be.
        self.commanded.clear()
        return Frameset.of(rgb, depth, self._camera_frames + 1, 1000.0 * sim.car.time_s, label_rad=label)
