"""The simulator's 2-D LiDAR (for the TinyLidarNet baseline): ray-cast in the pybullet scene."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.sim.car import CarState


@dataclass(frozen=True)
class LidarModel:
    """A Hokuyo-like 2-D scanner: 270°, 1081 beams, 10 m, on the car at `height_m`."""

    beams: int = 1081
    fov_rad: float = math.radians(270)
    range_m: float = 10.0
    height_m: float = 0.12
    foil_missing: float = 0.6  # share of beams on foil that return nothing
    foil_spurious: float = 0.3  # share that return a wrong, shorter range

    def scan(self, p, client: int, state: CarState, foil_bodies: set[int], rng: np.random.Generator):
        """Ranges [beams] in metres (inf = no return) from the car at `state` in pybullet's
        scene `client`. Beams that hit reflective foil come back wrong: missing, or a spurious
        short range."""
        angles = state.yaw + np.linspace(-self.fov_rad / 2, self.fov_rad / 2, self.beams)
        origin = np.array([state.x, state.y, self.height_m])
        directions = np.stack((np.cos(angles), np.sin(angles), np.zeros_like(angles)), axis=1)
        ends = origin + self.range_m * directions
        hits = p.rayTestBatch([origin.tolist()] * self.beams, ends.tolist(), physicsClientId=client)
        ranges = np.full(self.beams, np.inf)
        for index, (body, _, fraction, _, _) in enumerate(hits):
            if body < 0:
                continue
            if body in foil_bodies:
                draw = rng.random()
                if draw < self.foil_missing:
                    continue  # the beam is reflected away: no return
                if draw < self.foil_missing + self.foil_spurious:
                    ranges[index] = fraction * self.range_m * rng.uniform(0.1, 0.9)
                    continue
            ranges[index] = fraction * self.range_m
        return ranges
