"""The test hall in pybullet (headless, CPU rendering): floor, walls of pipes along both track
edges, boxes, and an RGB-D camera modelled on the D435i mounted on the car."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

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
    mount_forward_m: float = 0.10  # ahead of the pose the car model integrates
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


@dataclass(frozen=True)
class LidarModel:
    """A Hokuyo-like 2-D scanner: 270°, 1081 beams, 10 m, on the car at `height_m`."""

    beams: int = 1081
    fov_rad: float = math.radians(270)
    range_m: float = 10.0
    height_m: float = 0.12
    foil_missing: float = 0.6  # share of beams on foil that return nothing
    foil_spurious: float = 0.3  # share that return a wrong, shorter range


class World:
    """A pybullet scene of one track, built on entering the context. `render(state) -> (rgb
    uint8 [H, W, 3], depth uint16 [H, W] in mm, 0 = no return)`."""

    def __init__(self, track: Track, camera: CameraModel | None = None, seed: int = 0):
        self.track, self.camera = track, camera or CameraModel()
        self.seed = seed
        self.client = None

    def __enter__(self) -> World:
        """Connects a headless pybullet client and builds the scene."""
        import pybullet

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.rng = np.random.default_rng(self.seed)
        self._build()
        cam = self.camera
        aspect = cam.width / cam.height
        self._projection = pybullet.computeProjectionMatrixFOV(
            cam.vertical_fov_deg, aspect, cam.near_m, cam.max_range_m * 1.5, physicsClientId=self.client
        )
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.p.disconnect(self.client)
            self.client = None

    def _build(self) -> None:
        p, c = self.p, self.client
        # The hall floor: the track's extent plus a margin (a texture covers it once).
        low, high = self.track.centreline.min(axis=0) - 4.0, self.track.centreline.max(axis=0) + 4.0
        centre, half = (low + high) / 2, (high - low) / 2
        floor = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[half[0], half[1], 0.01], rgbaColor=[1, 1, 1, 1], physicsClientId=c
        )
        floor_body = p.createMultiBody(
            baseVisualShapeIndex=floor, basePosition=[centre[0], centre[1], -0.01], physicsClientId=c
        )
        texture = self.track.extras.get("floor", {}).get("texture", "concrete")
        if texture != "plain":
            p.changeVisualShape(
                floor_body, -1, textureUniqueId=self._floor_texture(texture), physicsClientId=c
            )
        lights = self.track.extras.get("lights", [])
        position = np.asarray(lights[0]["position"], float) if lights else np.array([3.0, 2.0, 3.0])
        self.light_direction = (position / np.linalg.norm(position)).tolist()
        wall = self.track.wall or {}
        radius, height = float(wall.get("radius_m", 0.05)), float(wall.get("height_m", 0.25))
        normal = np.stack((-self.track.tangent[:, 1], self.track.tangent[:, 0]), axis=1)
        # Reflective foil: [[s_start, s_end, "left" | "right" | "both"], …] along the centreline.
        foil = self.track.extras.get("foil", [])
        # Intersections and roundabout exits: [[s_start, s_end, side], …] with no wall, and
        # `branches`: corridors leaving there, as wall polylines [[x, y], …].
        openings = self.track.extras.get("openings", [])
        self.foil_bodies: set[int] = set()
        step = max(int(0.2 / 0.05), 1)  # a pipe segment every ~20 cm
        for side, name, color in ((1, "left", [0.15, 0.2, 0.7, 1]), (-1, "right", [0.7, 0.15, 0.15, 1])):
            edge = self.track.centreline + side * (self.track.width_m / 2 + radius) * normal
            for index in range(0, len(edge), step):
                start, end = edge[index], edge[(index + step) % len(edge)]
                s = self.track.s[index]
                if any(a <= s <= b and where in (name, "both") for a, b, where in openings):
                    continue  # a branch leaves the track here: no wall
                foiled = any(a <= s <= b and where in (name, "both") for a, b, where in foil)
                half = [float(np.linalg.norm(end - start)) / 2 + 0.01, radius, height / 2]
                yaw = math.atan2(end[1] - start[1], end[0] - start[0])
                middle = (start + end) / 2
                body = self._body(
                    half, (middle[0], middle[1], height / 2), yaw, [0.85, 0.85, 0.9, 1] if foiled else color
                )
                if foiled:
                    self.foil_bodies.add(body)
        for polyline in self.track.extras.get("branches", []):
            points = np.asarray(polyline, float)
            for start, end in zip(points[:-1], points[1:], strict=True):
                half = [float(np.linalg.norm(end - start)) / 2 + 0.01, radius, height / 2]
                middle = (start + end) / 2
                yaw = math.atan2(end[1] - start[1], end[0] - start[0])
                self._body(half, (middle[0], middle[1], height / 2), yaw, [0.3, 0.5, 0.3, 1])
        self.obstacles: list[tuple[np.ndarray, np.ndarray]] = []
        for box in self.track.extras.get("obstacles", []):
            self.add_box(box["position"], box["size"], box.get("color", [0.9, 0.6, 0.1, 1]))
        # Another car: a box driving along the centreline at a lateral offset and a speed.
        self.movers = []
        for mover in self.track.extras.get("dynamic_obstacles", []):
            half = [float(v) / 2 for v in mover.get("size", [0.5, 0.3, 0.2])]
            body = self._body(half, (0, 0, half[2]), 0.0, mover.get("color", [0.1, 0.7, 0.7, 1]))
            self.movers.append((body, mover, np.asarray(half[:2])))
        self.update(0.0)

    def _floor_texture(self, kind: str) -> int:
        """A procedural floor (mottled concrete, or tiles), written once as a PNG and loaded."""
        import tempfile

        from PIL import Image

        path = Path(tempfile.gettempdir()) / f"edge-sim-floor-{kind}-v1.png"
        if path.exists():  # the same seed makes the same picture: make it once per machine
            return self.p.loadTexture(str(path), physicsClientId=self.client)
        rng = np.random.default_rng(7)
        size = 1024
        if kind == "tiles":
            rows, cols = np.mgrid[0:size, 0:size] // 32
            image = np.where((rows + cols) % 2 == 0, 150, 95)[..., None].repeat(3, axis=2).astype(float)
        else:  # concrete: low-frequency blotches plus grain
            blotches = np.kron(rng.normal(0, 1, (64, 64)), np.ones((size // 64, size // 64)))
            image = (150 + 15 * blotches + rng.normal(0, 12, (size, size)))[..., None].repeat(3, axis=2)
        partial = path.with_suffix(f".{os.getpid()}.png")
        Image.fromarray(np.clip(image, 0, 255).astype(np.uint8)).save(partial)
        partial.replace(path)
        return self.p.loadTexture(str(path), physicsClientId=self.client)

    def _body(self, half_extents, position, yaw: float, color) -> int:
        """A static box that is seen (camera) and hit (LiDAR rays)."""
        p, c = self.p, self.client
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=color, physicsClientId=c)
        collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=c)
        return p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=collision,
            baseVisualShapeIndex=visual,
            basePosition=list(position),
            baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]),
            physicsClientId=c,
        )

    def add_box(self, position, size, color=(0.9, 0.6, 0.1, 1)) -> None:
        """A box resting on the floor: centre (x, y), size (x, y, z) in metres."""
        half = [float(v) / 2 for v in size]
        self._body(half, (position[0], position[1], half[2]), 0.0, list(color))
        self.obstacles.append((np.asarray(position[:2], float), np.asarray(half[:2])))

    def update(self, time_s: float) -> None:
        """Moves the dynamic obstacles to where they are at `time_s`."""
        self._mover_poses = []
        for body, mover, half in self.movers:
            s = float(mover.get("start_s", 0.0)) + float(mover.get("speed_m_s", 0.5)) * time_s
            heading = self.track.heading_at(s)
            lateral = float(mover.get("lateral_m", 0.0))
            centre = self.track.point_at(s) + lateral * np.array([-math.sin(heading), math.cos(heading)])
            self.p.resetBasePositionAndOrientation(
                body, [centre[0], centre[1], 0.1], self.p.getQuaternionFromEuler([0, 0, heading]),
                physicsClientId=self.client,
            )  # fmt: skip
            self._mover_poses.append((centre, heading, half))

    def hits_obstacle(self, x: float, y: float, radius_m: float) -> bool:
        """Whether a circle of `radius_m` around (x, y) touches a box obstacle, still or moving."""
        boxes = [(centre, 0.0, half) for centre, half in self.obstacles] + self._mover_poses
        for centre, heading, half in boxes:
            dx, dy = x - centre[0], y - centre[1]
            local = np.array(
                [
                    dx * math.cos(heading) + dy * math.sin(heading),
                    -dx * math.sin(heading) + dy * math.cos(heading),
                ]
            )
            nearest = np.clip(local, -half, half)
            if np.hypot(*(local - nearest)) < radius_m:
                return True
        return False

    def lidar(self, state: CarState, lidar: LidarModel | None = None) -> np.ndarray:
        """Ranges [beams] in metres (inf = no return) of a 2-D LiDAR on the car. Beams that hit
        reflective foil come back wrong: missing, or a spurious short range."""
        lidar = lidar or LidarModel()
        p = self.p
        angles = state.yaw + np.linspace(-lidar.fov_rad / 2, lidar.fov_rad / 2, lidar.beams)
        origin = np.array([state.x, state.y, lidar.height_m])
        directions = np.stack((np.cos(angles), np.sin(angles), np.zeros_like(angles)), axis=1)
        ends = origin + lidar.range_m * directions
        hits = p.rayTestBatch([origin.tolist()] * lidar.beams, ends.tolist(), physicsClientId=self.client)
        ranges = np.full(lidar.beams, np.inf)
        for index, (body, _, fraction, _, _) in enumerate(hits):
            if body < 0:
                continue
            if body in self.foil_bodies:
                draw = self.rng.random()
                if draw < lidar.foil_missing:
                    continue  # the beam is reflected away: no return
                if draw < lidar.foil_missing + lidar.foil_spurious:
                    ranges[index] = fraction * lidar.range_m * self.rng.uniform(0.1, 0.9)
                    continue
            ranges[index] = fraction * lidar.range_m
        return ranges

    def overhead(self, state: CarState, width: int = 640, height: int = 480, height_m: float = 30.0):
        """A ceiling camera looking straight down on the whole hall, with the car drawn as a
        red 0.45 × 0.25 m box: (rgb uint8 [height, width, 3], world→pixel function). For
        testing trajectory tracking from an overhead video, where the true path is known."""
        p, c = self.p, self.client
        if not hasattr(self, "_marker"):
            self._marker = self._body([0.225, 0.125, 0.06], (0, 0, -5), 0.0, [0.95, 0.05, 0.05, 1])
        low, high = self.track.centreline.min(axis=0) - 1.0, self.track.centreline.max(axis=0) + 1.0
        centre = (low + high) / 2
        extent = max((high - low)[1], (high - low)[0] * height / width)
        fov_deg = math.degrees(2 * math.atan(extent / 2 / height_m))
        view = p.computeViewMatrix(
            [centre[0], centre[1], height_m], [centre[0], centre[1], 0], [0, 1, 0], physicsClientId=c
        )
        projection = p.computeProjectionMatrixFOV(
            fov_deg, width / height, 1.0, 2 * height_m, physicsClientId=c
        )
        p.resetBasePositionAndOrientation(
            self._marker,
            [state.x, state.y, 0.06],
            p.getQuaternionFromEuler([0, 0, state.yaw]),
            physicsClientId=c,
        )
        try:
            _, _, rgba, _, _ = p.getCameraImage(
                width, height, view, projection, renderer=p.ER_TINY_RENDERER, physicsClientId=c
            )
        finally:  # the car camera must never see the marker
            p.resetBasePositionAndOrientation(self._marker, [0, 0, -5], [0, 0, 0, 1], physicsClientId=c)
        rgb = np.ascontiguousarray(np.reshape(rgba, (height, width, 4))[:, :, :3], dtype=np.uint8)
        matrix = np.asarray(projection).reshape(4, 4).T @ np.asarray(view).reshape(4, 4).T

        def to_pixel(points_xy: np.ndarray) -> np.ndarray:
            points = np.asarray(points_xy, float).reshape(-1, 2)
            homogeneous = np.c_[points, np.zeros(len(points)), np.ones(len(points))] @ matrix.T
            ndc = homogeneous[:, :2] / homogeneous[:, 3:4]
            return np.c_[(ndc[:, 0] + 1) / 2 * width - 0.5, (1 - ndc[:, 1]) / 2 * height - 0.5]

        return rgb, to_pixel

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
            lightDirection=self.light_direction,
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
