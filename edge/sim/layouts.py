"""Procedural track layouts from a seed: a closed loop of varied bends and width, checked
feasible (no tight bend, no part of the track near another) and then driven by the expert for a
lap without a crash before it is accepted.

Seeds are split so that training can never draw a test layout: `TEST_SEEDS` are the shipped
unseen layouts (`edge/sim/tracks/gen-test-*.json`), training drives draw from `TRAINING_SEEDS`
upwards.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from edge.sim.track import SAMPLE_M, Track, _catmull_rom_closed

TEST_SEEDS = (1, 2, 3)
TRAINING_SEEDS = 1000  # training layouts use seeds from here on
WIDTH_RANGE_M = (0.9, 1.5)
# The car's turning limit at the training speed: the perturbed expert laps left-hand hairpins
# down to 0.9 m of centreline radius (tracks ≥ 1.2 m wide), right-hand ones down to ~1.1 m (the
# F1TENTH servo mapping's clamp gives +0.31 / −0.26 rad). Bends are drawn down to it; a layout is
# kept only when the expert laps it both ways (`_expert_laps`), which the right-hand limit then
# decides. (The shipped unseen layouts, drawn when this was 1.0 m, are the same draws.)
MIN_BEND_RADIUS_M = 0.9
ATTEMPTS = 200
WALL = {"style": "pipe", "height_m": 0.25, "radius_m": 0.05}


class LayoutError(RuntimeError):
    pass


def random_layout(seed: int, width_m: float | None = None) -> tuple[Track, list[list[float]]]:
    """(track, its control points) for `seed`: the first feasible draw of a seeded sequence."""
    rng = np.random.default_rng(seed)
    for _ in range(ATTEMPTS):
        # A star-shaped loop: the radius a smooth function of the angle (a few low harmonics,
        # which make bends, straights and S-curves), stretched along x, sampled at jittered
        # angles.
        count = int(rng.integers(9, 15))
        angles = (np.arange(count) + rng.uniform(-0.3, 0.3, count)) * (2 * math.pi / count)
        harmonics = np.arange(2, 6)
        amplitude = rng.uniform(0.05, 0.55, len(harmonics)) / harmonics * 2
        phase = rng.uniform(0, 2 * math.pi, len(harmonics))
        wobble = (amplitude * np.cos(np.outer(angles, harmonics) + phase)).sum(axis=1)
        radii = rng.uniform(4.0, 7.0) * (1 + wobble)
        stretch = rng.uniform(1.0, 1.7)
        points = np.stack((stretch * radii * np.cos(angles), radii * np.sin(angles)), axis=1).round(3)
        width = round(float(width_m if width_m is not None else rng.uniform(*WIDTH_RANGE_M)), 3)
        track = Track(f"gen-{seed}", _catmull_rom_closed(points, SAMPLE_M), width, dict(WALL), {"seed": seed})
        if _feasible(track) and _expert_laps(track):
            return track, points.tolist()
    raise LayoutError(f"seed {seed}: no feasible layout in {ATTEMPTS} draws")


def _feasible(track: Track) -> bool:
    """Bends no tighter than MIN_BEND_RADIUS_M; any two places further apart than two widths
    along the track are at least two widths apart in the hall (no touching, no crossing)."""
    line, step = track.centreline, 6  # over ~30 cm
    heading = np.unwrap(np.arctan2(track.tangent[:, 1], track.tangent[:, 0]))
    turn, arc = np.abs(heading[step:] - heading[:-step]), track.s[step:] - track.s[:-step]
    if np.min(arc / np.maximum(turn, 1e-9)) < MIN_BEND_RADIUS_M:
        return False
    if not 25.0 <= track.length_m <= 80.0:
        return False
    sampled, s = line[::step], track.s[::step]
    apart = np.abs(s[:, None] - s[None, :])
    apart = np.minimum(apart, track.length_m - apart)
    distance = np.linalg.norm(sampled[:, None] - sampled[None, :], axis=2)
    return bool(np.all(distance[apart > 2.5 * track.width_m] > 2 * track.width_m + 0.3))


def _expert_laps(track: Track) -> bool:
    """The perturbed expert drives a lap each way without touching a wall."""
    from edge.sim.expert import ExpertDrive

    for variant in (track, track.reversed()):
        drive = ExpertDrive(variant, seed=0)
        for _ in drive.steps(int(drive.steps_for(1.05))):
            pass
        if drive.progress.crashed or drive.progress.laps < 1.0:
            return False
    return True


def write_layout(seed: int, path: Path, hall: str | dict = "paper", description: str = "") -> Path:
    """The layout of `seed` as a track file (what `Track.load` reads)."""
    track, points = random_layout(seed)
    data = {
        "name": path.stem,
        "description": description or f"Procedural layout, seed {seed}",
        "seed": seed,
        "control_points": points,
        "width_m": track.width_m,
        "wall": WALL,
        "floor": {"texture": "concrete"},
        "hall": hall,
    }
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path
