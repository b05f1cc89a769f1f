"""Procedural track layouts from a seed: a closed loop of varied bends and width, checked
feasible (no tight bend, no part of the track near another) and then driven by the expert for a
lap without a crash before it is accepted.

Seeds are split so that training can never draw a test layout: `TEST_SEEDS` are the shipped
unseen layouts (`edge/sim/tracks/gen-test-*.json`), training drives draw from `TRAINING_SEEDS`
upwards, DAgger's rounds from `DAGGER_SEEDS` and its validation layouts are
`DAGGER_VALIDATION_SEEDS`.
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
# DAgger's layouts (edge.dagger): the same generator with its bends allowed down to where the
# expert still laps both ways (the car's turning limit decides, not a radius), kept only with a
# bend under 0.95 m and one under 1.25 m each way; corridors 1.1-1.5 m wide.
TIGHT_MIN_BEND_RADIUS_M = 0.6
TIGHT_BENDS_M = (0.95, 1.25)
TIGHT_WIDTH_RANGE_M = (1.1, 1.5)
TIGHT_ATTEMPTS = 1000
DAGGER_SEEDS = 20_000  # DAgger's rounds draw their layouts from here on
# DAgger's validation layouts, declared before any DAgger model was trained: tight draws no
# round takes (its seeds stay below them) and no training drive either.
DAGGER_VALIDATION_SEEDS = tuple(range(30_000, 30_010))
WALL = {"style": "pipe", "height_m": 0.25, "radius_m": 0.05}


class LayoutError(RuntimeError):
    pass


def random_layout(
    seed: int, width_m: float | None = None, tight: bool = False
) -> tuple[Track, list[list[float]]]:
    """(track, its control points) for `seed`: the first feasible draw of a seeded sequence.
    `tight` (DAgger's layouts): bends down to TIGHT_MIN_BEND_RADIUS_M, kept only where the
    tightest bend is under TIGHT_BENDS_M[0] and each way's under TIGHT_BENDS_M[1]."""
    rng = np.random.default_rng(seed)
    for _ in range(TIGHT_ATTEMPTS if tight else ATTEMPTS):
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
        widths = TIGHT_WIDTH_RANGE_M if tight else WIDTH_RANGE_M
        width = round(float(width_m if width_m is not None else rng.uniform(*widths)), 3)
        track = Track(f"gen-{seed}", _catmull_rom_closed(points, SAMPLE_M), width, dict(WALL), {"seed": seed})
        if tight:
            bends = tightest_bends(track)
            if min(bends) >= TIGHT_BENDS_M[0] or max(bends) >= TIGHT_BENDS_M[1]:
                continue
        if _feasible(track, min_bend_m=TIGHT_MIN_BEND_RADIUS_M if tight else MIN_BEND_RADIUS_M) and (
            _expert_laps(track)
        ):
            return track, points.tolist()
    raise LayoutError(f"seed {seed}: no feasible layout in {TIGHT_ATTEMPTS if tight else ATTEMPTS} draws")


def tightest_bends(track: Track) -> tuple[float, float]:
    """The centreline radius of the tightest left-hand and right-hand bend (m, over ~30 cm;
    inf where it never turns that way)."""
    step = 6
    heading = np.unwrap(np.arctan2(track.tangent[:, 1], track.tangent[:, 0]))
    turn, arc = heading[step:] - heading[:-step], track.s[step:] - track.s[:-step]
    radius = arc / np.maximum(np.abs(turn), 1e-9)
    left, right = radius[turn > 0], radius[turn < 0]
    return (float(left.min()) if len(left) else math.inf, float(right.min()) if len(right) else math.inf)


def _feasible(track: Track, apart_m: float | None = None, min_bend_m: float = MIN_BEND_RADIUS_M) -> bool:
    """Bends no tighter than `min_bend_m`; any two places further apart than two widths
    along the track are at least `apart_m` apart in the hall (default two widths and 0.3 m: no
    touching, no crossing)."""
    line, step = track.centreline, 6  # over ~30 cm
    if min(tightest_bends(track)) < min_bend_m:
        return False
    if not 25.0 <= track.length_m <= 80.0:
        return False
    sampled, s = line[::step], track.s[::step]
    apart = np.abs(s[:, None] - s[None, :])
    apart = np.minimum(apart, track.length_m - apart)
    distance = np.linalg.norm(sampled[:, None] - sampled[None, :], axis=2)
    apart_m = 2 * track.width_m + 0.3 if apart_m is None else apart_m
    return bool(np.all(distance[apart > 2.5 * track.width_m] > apart_m))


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


def write_layout(
    seed: int, path: Path, hall: str | dict = "paper", description: str = "", generator=None,
    reverse: bool = False,
) -> Path:  # fmt: skip
    """The layout of `seed` (by `generator`, default `random_layout`) as a track file (what
    `Track.load` reads); `reverse`: driven the other way round."""
    track, points = (generator or random_layout)(seed)
    data = {
        "name": path.stem,
        "description": description or f"Procedural layout, seed {seed}",
        "seed": seed,
        "control_points": points[::-1] if reverse else points,
        "width_m": track.width_m,
        "wall": WALL,
        "floor": {"texture": "concrete"},
        "hall": hall,
    }
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


# A second generator, for layouts outside training (the study's declared out-of-distribution
# family, edge/analysis/ood_family.json): not `random_layout`'s star-shaped loop of low
# harmonics but a polygon with rounded corners, hairpins (turns of 150 degrees and more) down to the
# car's turning limit, and chicanes on its long sides (a lateral bump: S-bends turning both ways
# in a row). Seeds of its own; kept only when the expert laps it both ways, as above.
COMPOSED_RADIUS_M = (1.15, 1.6)  # corner and chicane radii (the right-hand limit is ~1.1 m)


def composed_layout(seed: int) -> tuple[Track, list[list[float]]]:
    """(track, its control points) for `seed` of the composed generator."""
    rng = np.random.default_rng(50_000 + seed)
    for _ in range(ATTEMPTS):
        # A polygon around the origin with one or two spikes: a far corner between two near ones
        # turns the track through a hairpin.
        count = int(rng.integers(4, 7))
        angles = (np.arange(count) + rng.uniform(-0.15, 0.15, count)) * (2 * math.pi / count)
        radii = rng.uniform(3.0, 5.5, count)
        spikes = [0] + ([count // 2] if count >= 5 and rng.random() < 0.5 else [])
        radii[spikes] = rng.uniform(13.0, 17.0, len(spikes))
        corners = np.stack((radii * np.cos(angles), radii * np.sin(angles)), axis=1)
        try:
            points = _rounded_polygon(corners, rng).round(3)
        except LayoutError:
            continue
        width = round(float(rng.uniform(1.2, 1.35)), 3)
        line = _catmull_rom_closed(points, SAMPLE_M)
        track = Track(f"composed-{seed}", line, width, dict(WALL), {"seed": seed})
        hairpin = np.max(np.abs(_corner_turns(corners))) >= math.radians(150)
        # Corridors may run closer than random_layout's (a hairpin's arms 2.3 m apart): 0.6 m of
        # floor between their walls.
        if hairpin and _feasible(track, width + 0.6) and _expert_laps(track):
            return track, points.tolist()
    raise LayoutError(f"composed seed {seed}: no feasible layout in {ATTEMPTS} draws")


def _corner_turns(corners: np.ndarray) -> np.ndarray:
    """The signed turn at each corner (left +), radians."""
    incoming = corners - np.roll(corners, 1, axis=0)
    outgoing = np.roll(corners, -1, axis=0) - corners
    cross = incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0]
    return np.arctan2(cross, (incoming * outgoing).sum(axis=1))


def _rounded_polygon(corners: np.ndarray, rng: np.random.Generator, step_m: float = 0.25) -> np.ndarray:
    """Points every ~`step_m` along the polygon with arcs at its corners (a radius each) and
    chicanes on the sides long enough for one; LayoutError when the arcs do not fit."""
    count, turns = len(corners), _corner_turns(corners)
    radius = rng.uniform(*COMPOSED_RADIUS_M, count)
    tangent = radius * np.tan(np.abs(turns) / 2)  # from a corner to where its arc begins and ends
    points = []
    for i in range(count):
        corner, following = corners[i], corners[(i + 1) % count]
        side = following - corner
        length = float(np.linalg.norm(side))
        direction = side / length
        straight = length - tangent[i] - tangent[(i + 1) % count]
        if straight < 1.0:
            raise LayoutError("corners too close for their arcs")
        # The arc at corner i, from the side before to this one.
        before = corner - corners[i - 1]
        before /= np.linalg.norm(before)
        left = np.array((-before[1], before[0])) * np.sign(turns[i])
        centre = corner - before * tangent[i] + left * radius[i]
        start = math.atan2(*(corner - before * tangent[i] - centre)[::-1])
        sweep = np.linspace(0, turns[i], max(int(abs(turns[i]) * radius[i] / step_m), 2), endpoint=False)
        points += [centre + radius[i] * np.array((math.cos(start + a), math.sin(start + a))) for a in sweep]
        # The side, with a chicane on it where there is room: an outward bump of amplitude A
        # over a wavelength long enough for its bends to stay at or above the radius range.
        offset = np.zeros(max(int(straight / step_m), 2))
        along = np.linspace(0, straight, len(offset), endpoint=False)
        amplitude = rng.uniform(0.5, 1.1)
        wavelength = math.pi * math.sqrt(2 * amplitude * COMPOSED_RADIUS_M[0]) * rng.uniform(1.0, 1.4)
        if straight > wavelength + 2.0 and rng.random() < 0.8:
            first = rng.uniform(1.0, straight - wavelength - 1.0)
            inside = (along >= first) & (along < first + wavelength)
            outward = -np.sign(turns[(i + 1) % count]) or 1.0  # away from the turn that follows
            phase = 2 * math.pi * (along[inside] - first) / wavelength
            offset[inside] = outward * amplitude * (1 - np.cos(phase)) / 2
        normal = np.array((-direction[1], direction[0]))
        base = corner + direction * tangent[i]
        points += [base + direction * a + normal * o for a, o in zip(along, offset, strict=True)]
    return np.asarray(points)
