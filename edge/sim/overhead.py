"""A ceiling camera looking straight down on the whole hall: for testing trajectory tracking
from an overhead video, where the true path is known."""

from __future__ import annotations

import math

import numpy as np

from edge.sim.car import CarState
from edge.sim.scene import Scene

CAR_HALF_EXTENTS_M = (0.225, 0.125, 0.06)  # the car as a red 0.45 × 0.25 m box
_HIDDEN = (0, 0, -5)  # where the car's box waits, under the floor, while the car's camera draws


class Overhead:
    """Draws `scene` from `height_m` above its centre, the car drawn at its pose."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.marker = scene.body(list(CAR_HALF_EXTENTS_M), _HIDDEN, 0.0, [0.95, 0.05, 0.05, 1])

    def draw(self, state: CarState, width: int = 640, height: int = 480, height_m: float = 30.0):
        """(rgb uint8 [height, width, 3], world→pixel function)."""
        p, c, track = self.scene.p, self.scene.client, self.scene.track
        low, high = track.centreline.min(axis=0) - 1.0, track.centreline.max(axis=0) + 1.0
        centre = (low + high) / 2
        extent = max((high - low)[1], (high - low)[0] * height / width)
        fov_deg = math.degrees(2 * math.atan(extent / 2 / height_m))
        view = p.computeViewMatrix(
            [centre[0], centre[1], height_m], [centre[0], centre[1], 0], [0, 1, 0], physicsClientId=c
        )
        projection = p.computeProjectionMatrixFOV(
            fov_deg, width / height, 1.0, 2 * height_m, physicsClientId=c
        )
        at, turned = [state.x, state.y, CAR_HALF_EXTENTS_M[2]], p.getQuaternionFromEuler([0, 0, state.yaw])
        p.resetBasePositionAndOrientation(self.marker, at, turned, physicsClientId=c)
        try:
            _, _, rgba, _, _ = p.getCameraImage(
                width, height, view, projection, renderer=p.ER_TINY_RENDERER, physicsClientId=c
            )
        finally:  # the car camera must never see the marker
            p.resetBasePositionAndOrientation(self.marker, list(_HIDDEN), [0, 0, 0, 1], physicsClientId=c)
        rgb = np.ascontiguousarray(np.reshape(rgba, (height, width, 4))[:, :, :3], dtype=np.uint8)
        matrix = np.asarray(projection).reshape(4, 4).T @ np.asarray(view).reshape(4, 4).T

        def to_pixel(points_xy: np.ndarray) -> np.ndarray:
            points = np.asarray(points_xy, float).reshape(-1, 2)
            homogeneous = np.c_[points, np.zeros(len(points)), np.ones(len(points))] @ matrix.T
            ndc = homogeneous[:, :2] / homogeneous[:, 3:4]
            return np.c_[(ndc[:, 0] + 1) / 2 * width - 0.5, (1 - ndc[:, 1]) / 2 * height - 0.5]

        return rgb, to_pixel
