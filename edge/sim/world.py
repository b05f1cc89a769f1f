"""The test hall in pybullet (headless, CPU rendering): floor, walls of pipes along both track
edges, boxes, and an RGB-D camera modelled on the D435i mounted on the car."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.camera import Intrinsics
from edge.sim.car import CarState
from edge.sim.track import Track


@dataclass(frozen=True)
class CameraModel:
    """The D435i color camera (depth aligned to it), mounted looking forward on the car."""

    width: int = 848
    height: int = 480
    vertical_fov_deg: float = 42.0  # 69° horizontal at 848×480
    mount_forward_m: float = 0.10  # ahead of the rear axle... of the car's reference point
    mount_height_m: float = 0.15
    pitch_down_deg: float = 5.0
    near_m: float = 0.1
    max_range_m: float = 10.0
    depth_noise_at_1m_m: float = 0.002  # grows with the square of the distance
    hole_fraction: float = 0.005

    @property
    def intrinsics(self) -> Intrinsics:
        fy = (self.height / 2) / math.tan(math.radians(self.vertical_fov_deg) / 2)
        return Intrinsics(self.width, self.height, fy, fy, (self.width - 1) / 2, (self.height - 1) / 2)


class World:
    """A pybullet scene of one track. `render(state) -> (rgb uint8 [H, W, 3], depth uint16
    [H, W] in mm, 0 = no return)`."""

    def __init__(self, track: Track, camera: CameraModel | None = None, seed: int = 0):
        import pybullet

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.track, self.camera = track, camera or CameraModel()
        self.rng = np.random.default_rng(seed)
        self._build()
        cam = self.camera
        aspect = cam.width / cam.height
        self._projection = pybullet.computeProjectionMatrixFOV(
            cam.vertical_fov_deg, aspect, cam.near_m, cam.max_range_m * 1.5, physicsClientId=self.client
        )

    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(self.client)
            self.client = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _build(self) -> None:
        p, c = self.p, self.client
        floor = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[40, 40, 0.01], rgbaColor=[0.45, 0.45, 0.43, 1], physicsClientId=c
        )
        p.createMultiBody(baseVisualShapeIndex=floor, basePosition=[0, 0, -0.01], physicsClientId=c)
        wall = self.track.wall or {}
        radius, height = float(wall.get("radius_m", 0.05)), float(wall.get("height_m", 0.25))
        normal = np.stack((-self.track.tangent[:, 1], self.track.tangent[:, 0]), axis=1)
        step = max(int(0.2 / 0.05), 1)  # a pipe segment every ~20 cm
        for side, color in ((1, [0.15, 0.2, 0.7, 1]), (-1, [0.7, 0.15, 0.15, 1])):
            edge = self.track.centreline + side * (self.track.width_m / 2 + radius) * normal
            for index in range(0, len(edge), step):
                start, end = edge[index], edge[(index + step) % len(edge)]
                length = float(np.linalg.norm(end - start)) + 0.02
                yaw = math.atan2(end[1] - start[1], end[0] - start[0])
                shape = p.createVisualShape(
                    p.GEOM_BOX,
                    halfExtents=[length / 2, radius, height / 2],
                    rgbaColor=color,
                    physicsClientId=c,
                )
                middle = (start + end) / 2
                orientation = p.getQuaternionFromEuler([0, 0, yaw])
                p.createMultiBody(
                    baseVisualShapeIndex=shape,
                    basePosition=[middle[0], middle[1], height / 2],
                    baseOrientation=orientation,
                    physicsClientId=c,
                )
        for box in self.track.extras.get("obstacles", []):
            self.add_box(box["position"], box["size"], box.get("color", [0.9, 0.6, 0.1, 1]))

    def add_box(self, position, size, color=(0.9, 0.6, 0.1, 1)) -> None:
        """A box resting on the floor: centre (x, y), size (x, y, z) in metres."""
        p, c = self.p, self.client
        half = [s / 2 for s in size]
        shape = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(color), physicsClientId=c)
        p.createMultiBody(
            baseVisualShapeIndex=shape, basePosition=[position[0], position[1], half[2]], physicsClientId=c
        )

    def render(self, state: CarState) -> tuple[np.ndarray, np.ndarray]:
        p, cam = self.p, self.camera
        forward = np.array([math.cos(state.yaw), math.sin(state.yaw)])
        eye = np.array([*(np.array([state.x, state.y]) + cam.mount_forward_m * forward), cam.mount_height_m])
        pitch = math.radians(cam.pitch_down_deg)
        direction = np.array([forward[0] * math.cos(pitch), forward[1] * math.cos(pitch), -math.sin(pitch)])
        view = p.computeViewMatrix(
            eye.tolist(), (eye + direction).tolist(), [0, 0, 1], physicsClientId=self.client
        )
        _, _, rgba, depth_buffer, _ = p.getCameraImage(
            cam.width,
            cam.height,
            view,
            self._projection,
            renderer=p.ER_TINY_RENDERER,
            physicsClientId=self.client,
        )
        rgb = np.ascontiguousarray(np.reshape(rgba, (cam.height, cam.width, 4))[:, :, :3], dtype=np.uint8)
        near, far = cam.near_m, cam.max_range_m * 1.5
        buffer = np.reshape(depth_buffer, (cam.height, cam.width))
        distance = far * near / (far - (far - near) * buffer)  # along the optical axis (z), metres
        noise = self.rng.normal(0.0, 1.0, distance.shape) * cam.depth_noise_at_1m_m * distance**2
        depth_mm = np.rint((distance + noise) * 1000.0)
        depth_mm[(distance > cam.max_range_m) | (self.rng.random(distance.shape) < cam.hole_fraction)] = 0
        return rgb, np.clip(depth_mm, 0, 65535).astype(np.uint16)
