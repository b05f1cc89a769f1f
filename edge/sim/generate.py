"""Training data from the simulator: the expert drives the layouts in both directions and
its drives are written as episodes in the format `edge-run --record` writes (edge.episodes),
so the dataset builder treats simulated and real drives alike."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from edge.sim.car import Car, CarParameters
from edge.sim.drive import start_state
from edge.sim.expert import PurePursuit
from edge.sim.track import Track
from edge.sim.world import CameraModel, World
from runtime.config import SteeringSettings
from runtime.frames import Frameset, SourceInfo
from runtime.record import EpisodeRecorder
from runtime.vesc import Command


def expert_episode(
    track: Track,
    out: Path,
    camera: CameraModel,
    laps: float = 1.0,
    duty: float = 0.09,
    fps: float = 30.0,
    seed: int = 0,
) -> Path:
    """Renders the expert's drive frame by frame and records it; returns the episode dir."""
    steering = SteeringSettings()
    car = Car(start_state(track), CarParameters(), steering)
    expert = PurePursuit(track, seed=seed)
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
    recorder = EpisodeRecorder(out, info, driver="expert", extra={"track": track.name, "seed": seed})
    dt = 1.0 / fps
    frames = int(laps * track.length_m / (duty * car.parameters.speed_per_duty_m_s) * fps * 1.1)
    with World(track, camera, seed=seed) as world:
        for index in tqdm(range(frames), desc=track.name, unit="frame", leave=False):
            rgb, depth = world.render(car.state)
            angle = expert.steering(car.state, dt)
            servo = steering.servo_for(angle)
            frameset = Frameset.of(rgb, depth, index + 1, 1000.0 * car.time_s)
            recorder.write(frameset, angle, Command(servo=servo, duty=duty, time_s=car.time_s))
            car.command(servo=servo, duty=duty)
            car.advance(dt)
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
