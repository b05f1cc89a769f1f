"""Tracks from files: a closed centreline, a width, walls on both edges.

A track file (JSON) names the track and gives `control_points` [[x, y], …] in metres (a
closed loop, not repeating the first point), `width_m`, and optional `wall` (height,
radius, style), `floor`, `lights` and `obstacles` for the renderer. The centreline is the
periodic Catmull-Rom spline through the control points, sampled every ~5 cm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.errors import EdgeError

TRACKS = Path(__file__).with_name("tracks")
SAMPLE_M = 0.05


class TrackError(EdgeError, ValueError):
    pass


def _catmull_rom_closed(points: np.ndarray, spacing: float) -> np.ndarray:
    count = len(points)
    dense = []
    for i in range(count):
        p0, p1, p2, p3 = (points[(i + k) % count] for k in (-1, 0, 1, 2))
        steps = max(int(np.ceil(np.linalg.norm(p2 - p1) / spacing)), 2)
        t = np.linspace(0.0, 1.0, steps, endpoint=False)[:, None]
        dense.append(
            0.5
            * (
                2 * p1
                + (-p0 + p2) * t
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
            )
        )
    return np.concatenate(dense)


@dataclass
class Track:
    name: str
    centreline: np.ndarray  # [N, 2], closed (the last point joins the first)
    width_m: float
    wall: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        following = np.roll(self.centreline, -1, axis=0)
        self.segment = following - self.centreline
        self.segment_length = np.linalg.norm(self.segment, axis=1)
        self.s = np.concatenate(([0.0], np.cumsum(self.segment_length)[:-1]))
        self.length_m = float(self.segment_length.sum())
        self.tangent = self.segment / self.segment_length[:, None]

    @classmethod
    def load(cls, name_or_path: str | Path) -> Track:
        """A shipped track by name (see `available()`), or a track file by path."""
        path = Path(name_or_path)
        if not path.suffix:
            path = TRACKS / f"{name_or_path}.json"
        if not path.is_file():
            raise TrackError(f"{name_or_path}: no such track; shipped tracks: {', '.join(available())}")
        try:
            data = json.loads(path.read_text())
            points = np.asarray(data["control_points"], dtype=np.float64)
            width = float(data["width_m"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
            raise TrackError(f"{path}: not a valid track file: {error}") from None
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 4:
            raise TrackError(f"{path}: control_points must be at least 4 [x, y] pairs")
        if not 0.4 <= width <= 5.0:
            raise TrackError(f"{path}: width_m = {width} is out of range; allowed 0.4 … 5.0")
        extras = {k: v for k, v in data.items() if k not in ("name", "control_points", "width_m", "wall")}
        return cls(
            data.get("name", path.stem),
            _catmull_rom_closed(points, SAMPLE_M),
            width,
            data.get("wall", {}),
            extras,
        )

    def project(self, point) -> tuple[float, float, int]:
        """(arc length s along the centreline, signed lateral offset (left +), segment index)."""
        point = np.asarray(point, dtype=np.float64)
        relative = point - self.centreline
        along = np.clip((relative * self.segment).sum(axis=1) / self.segment_length**2, 0.0, 1.0)
        nearest = self.centreline + along[:, None] * self.segment
        distance = np.linalg.norm(point - nearest, axis=1)
        index = int(np.argmin(distance))
        cross = self.tangent[index, 0] * relative[index, 1] - self.tangent[index, 1] * relative[index, 0]
        return (
            float(self.s[index] + along[index] * self.segment_length[index]),
            float(np.copysign(distance[index], cross)),
            index,
        )

    def point_at(self, s: float) -> np.ndarray:
        s = s % self.length_m
        index = int(np.searchsorted(self.s, s, side="right") - 1)
        return self.centreline[index] + (s - self.s[index]) * self.tangent[index]

    def heading_at(self, s: float) -> float:
        index = int(np.searchsorted(self.s, s % self.length_m, side="right") - 1)
        return float(np.arctan2(self.tangent[index, 1], self.tangent[index, 0]))

    def reversed(self) -> Track:
        """The same track driven the other way round."""
        return Track(
            self.name + "-reversed", self.centreline[::-1].copy(), self.width_m, self.wall, self.extras
        )


def available() -> list[str]:
    return sorted(path.stem for path in TRACKS.glob("*.json"))
