"""Training data from the simulator: the expert drives the layouts in both directions and
its drives are written as episodes in the format `edge-run --record` writes (edge.episodes),
so the dataset builder treats simulated and real drives alike.

The car does not drive the expert's command exactly: a slow random perturbation (an
Ornstein-Uhlenbeck process, `perturbation_rad` standard deviation) is added to what reaches the
servo, while the label (`steering_rad`) stays the expert's own command. The car then wanders
off the centreline and the data shows how the expert steers back (noise injection as in DART,
Laskey et al. 2017); a model trained on perfect centreline drives alone never sees a recovery.
Lap intervals (`laps_ms` in episode.json: [start, end) in frame timestamps, one per lap begun,
the last one partial) tell the dataset builder which lap each frame belongs to.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from edge.sim.car import Car, CarParameters
from edge.sim.drive import Progress, start_state
from edge.sim.expert import PurePursuit
from edge.sim.track import Track
from edge.sim.world import CameraModel, World
from runtime.config import SteeringSettings
from runtime.frames import Frameset, SourceInfo
from runtime.record import EpisodeRecorder
from runtime.vesc import Command


class PerturbedExpert:
    """The expert's command (the label) and what reaches the servo: the command plus an
    Ornstein-Uhlenbeck perturbation of standard deviation `perturbation_rad`."""

    def __init__(
        self, track: Track, seed: int, dt: float, perturbation_rad: float, perturbation_time_s: float
    ):
        self.expert = PurePursuit(track, seed=seed)
        self.rng = np.random.default_rng(seed + 1000)
        self.dt, self.sigma = dt, perturbation_rad
        self.decay = np.exp(-dt / perturbation_time_s)
        self.perturbation = 0.0

    def commands(self, car: Car) -> tuple[float, float]:
        """(label, executed) wheel angles in rad for the car where it is now."""
        angle = self.expert.steering(car.state, self.dt)
        self.perturbation = self.decay * self.perturbation + np.sqrt(1 - self.decay**2) * self.rng.normal(
            0, self.sigma
        )
        return angle, angle + self.perturbation


def expert_episode(
    track: Track,
    out: Path,
    camera: CameraModel,
    laps: float = 1.0,
    duty: float = 0.09,
    fps: float = 30.0,
    seed: int = 0,
    perturbation_rad: float = 0.06,
    perturbation_time_s: float = 0.6,
) -> Path:
    """Renders the expert's drive frame by frame and records it; returns the episode dir."""
    steering = SteeringSettings()
    car = Car(start_state(track), CarParameters(), steering)
    dt = 1.0 / fps
    expert = PerturbedExpert(track, seed, dt, perturbation_rad, perturbation_time_s)
    info = SourceInfo(
        f"simulator ({track.name})",
        camera.width,
        camera.height,
        fps,
        True,
        True,
        0.001,
        camera.intrinsics,
        False,
    )
    direction = "reversed" if track.name.endswith("-reversed") else "forward"
    extra = {"track": track.name, "direction": direction, "seed": seed, "perturbation_rad": perturbation_rad}
    recorder = EpisodeRecorder(out, info, driver="expert", extra=extra)
    frames = int(laps * track.length_m / (duty * car.parameters.speed_per_duty_m_s) * fps * 1.1)
    progress = Progress(track, car.state, car.parameters.half_width_m)
    lap_starts_ms = [0.0]
    try:
        with World(track, camera, seed=seed) as world:
            for index in tqdm(range(frames), desc=track.name, unit="frame", leave=False):
                rgb, depth = world.render(car.state)
                angle, executed = expert.commands(car)
                servo = steering.servo_for(executed)
                frameset = Frameset.of(rgb, depth, index + 1, 1000.0 * car.time_s)
                recorder.write(frameset, angle, Command(servo=servo, duty=duty, time_s=car.time_s))
                car.command(servo=servo, duty=duty)
                car.advance(dt)
                completed = len(progress.lap_times_s)
                progress.update(car.state, car.time_s)
                if progress.crashed:
                    break
                if len(progress.lap_times_s) > completed:
                    lap_starts_ms.append(1000.0 * car.time_s)
    finally:
        ends_ms = lap_starts_ms[1:] + [1000.0 * car.time_s]
        recorder.meta["laps_ms"] = [[start, end] for start, end in zip(lap_starts_ms, ends_ms, strict=True)]
        recorder.meta["crashed"] = progress.crashed
        recorder.close()
    return recorder.directory


def generate(
    tracks: list[str], out: Path, camera: CameraModel, laps: float = 1.0, seed: int = 0
) -> list[Path]:
    """Each track clockwise and anti-clockwise."""
    episodes = []
    for name in tracks:
        track = Track.load(name)
        for index, variant in enumerate((track, track.reversed())):
            episodes.append(expert_episode(variant, out, camera, laps=laps, seed=seed + index))
    return episodes
