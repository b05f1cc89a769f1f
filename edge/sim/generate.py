"""Training data from the simulator: the perturbed expert (`edge.sim.expert.ExpertDrive`)
drives the layouts in both directions and its drives are written as episodes in the format
`edge-run --record` writes (edge.episodes), so the dataset builder treats simulated and real
drives alike. The label (`steering_rad`) is the expert's own command, the servo what the car
was sent (command + perturbation). Lap intervals (`laps_ms` in episode.json: [start, end) in
frame timestamps, one per lap begun, the last one partial) tell the dataset builder which lap
each frame belongs to.

With `randomize`, every drive happens in a hall drawn afresh (edge.sim.hall: pipe colour, floor,
light, walls, clutter, exposure, white balance) with the camera's height and pitch jittered, and
procedural layouts (edge.sim.layouts, training seeds only, corridor 0.9-1.5 m wide) join the
shipped training layouts: a model must learn the geometry of a corridor, not one hall's colours.
The draw is recorded in each episode's metadata.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from tqdm import tqdm

from edge.sim.camera_model import CameraModel
from edge.sim.expert import TRAINING_DUTY, ExpertDrive
from edge.sim.hall import Hall
from edge.sim.layouts import TRAINING_SEEDS, random_layout
from edge.sim.track import Track
from edge.sim.world import World
from runtime.frames import Frameset, SourceInfo
from runtime.record import EpisodeRecorder
from runtime.vesc import Command


def expert_episode(
    track: Track,
    out: Path,
    camera: CameraModel,
    laps: float = 1.0,
    duty: float = TRAINING_DUTY,
    fps: float = 30.0,
    seed: int = 0,
    perturbation_rad: float = 0.06,
    perturbation_time_s: float = 0.6,
    hall: Hall | None = None,
) -> Path:
    """Renders the expert's drive frame by frame and records it (in `hall`, or the track
    file's); returns the episode dir."""
    drive = ExpertDrive(track, duty, 1.0 / fps, seed, perturbation_rad, perturbation_time_s)
    car = drive.car
    info = SourceInfo(
        f"simulator ({track.name})",
        camera.width,
        camera.height,
        fps,
        has_depth=True,
        depth_aligned_to_color=camera.depth_aligned,
        depth_units_m=0.001,
        intrinsics=camera.intrinsics,
        realtime=False,
        **camera.calibration(),
    )
    direction = "reversed" if track.name.endswith("-reversed") else "forward"
    extra = {"track": track.name, "direction": direction, "seed": seed, "perturbation_rad": perturbation_rad,
             "steering_limits_rad": list(drive.steering.limits_rad)}  # fmt: skip
    if hall is not None:
        extra["hall"] = hall.to_dict()
        extra["camera"] = {"mount_height_m": camera.mount_height_m, "pitch_down_deg": camera.pitch_down_deg}
        extra["width_m"] = track.width_m
    recorder = EpisodeRecorder(out, info, driver="expert", extra=extra, labels="expert")
    frames = int(laps * track.length_m / drive.speed_m_s * fps * 1.1)
    with recorder, World(track, camera, seed=seed, hall=hall) as world:
        try:
            steps = drive.steps(frames)
            for index, (label, executed) in enumerate(
                tqdm(steps, total=frames, desc=track.name, unit="frame", leave=False)
            ):
                rgb, depth = world.render(car.state)
                servo = drive.steering.servo_for(executed)
                frameset = Frameset.of(rgb, depth, index + 1, 1000.0 * car.time_s)
                recorder.write(frameset, label, Command(servo=servo, duty=duty, time_s=car.time_s))
        finally:
            starts_ms = [1000.0 * start for start in drive.lap_starts_s]
            ends_ms = starts_ms[1:] + [1000.0 * car.time_s]
            recorder.meta["laps_ms"] = [[start, end] for start, end in zip(starts_ms, ends_ms, strict=True)]
            recorder.meta["crashed"] = drive.progress.crashed
    return recorder.directory


def generate(
    tracks: list[str],
    out: Path,
    camera: CameraModel,
    laps: float = 1.0,
    seed: int = 0,
    randomize: bool = False,
    layouts: int = 0,
) -> list[Path]:
    """Each track clockwise and anti-clockwise; with `layouts`, that many procedural layouts
    too. `randomize`: a random hall and camera jitter for every drive."""
    rng = np.random.default_rng(seed)
    chosen = [Track.load(name) for name in tracks]
    chosen += [random_layout(TRAINING_SEEDS + 100 * seed + index)[0] for index in range(layouts)]
    episodes = []
    for track in chosen:
        for index, variant in enumerate((track, track.reversed())):
            hall, view = None, camera
            if randomize:
                hall = Hall.randomized(rng)
                view = dataclasses.replace(
                    camera,
                    mount_height_m=float(rng.uniform(0.13, 0.18)),
                    pitch_down_deg=float(rng.uniform(2.0, 8.0)),
                )
            episodes.append(expert_episode(variant, out, view, laps=laps, seed=seed + index, hall=hall))
    return episodes
