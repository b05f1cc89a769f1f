"""The expert driver: pure pursuit on the centreline, with a human-like lag and noise."""

from __future__ import annotations

import numpy as np

from edge.sim.car import CarState
from edge.sim.track import Track


class PurePursuit:
    """`steering(state) -> rad`: the arc through a point `lookahead_m` ahead on the
    centreline; a first-order lag (`lag_s`) and Gaussian noise make it drive like a person."""

    def __init__(
        self,
        track: Track,
        lookahead_m: float = 0.7,
        wheelbase_m: float = 0.33,
        max_steering_rad: float = 0.4,
        lag_s: float = 0.1,
        noise_rad: float = 0.01,
        seed: int = 0,
    ):
        self.track, self.lookahead_m, self.wheelbase_m = track, lookahead_m, wheelbase_m
        self.max_steering_rad, self.lag_s, self.noise_rad = max_steering_rad, lag_s, noise_rad
        self.rng = np.random.default_rng(seed)
        self._output = 0.0

    def steering(self, state: CarState, dt: float) -> float:
        s, _, _ = self.track.project((state.x, state.y))
        target = self.track.point_at(s + self.lookahead_m)
        dx, dy = target[0] - state.x, target[1] - state.y
        alpha = np.arctan2(dy, dx) - state.yaw
        distance = max(np.hypot(dx, dy), 1e-6)
        wanted = np.arctan2(2 * self.wheelbase_m * np.sin(alpha), distance)
        wanted = float(
            np.clip(
                wanted + self.rng.normal(0, self.noise_rad), -self.max_steering_rad, self.max_steering_rad
            )
        )
        blend = 1 - np.exp(-dt / self.lag_s) if self.lag_s > 0 else 1.0
        self._output += (wanted - self._output) * blend
        return self._output
