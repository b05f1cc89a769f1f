"""The test hall in pybullet (headless, CPU rendering): floor, walls of pipes along both track
edges, boxes, the room around the track (edge.sim.hall), and an RGB-D camera modelled on the
D435i mounted on the car."""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.camera import D435I_COLOR_BESIDE_DEPTH_M, D435I_HEIGHT, D435I_WIDTH, Intrinsics, depth_to_color
from edge.sim.car import CarState
from edge.sim.hall import Hall
from edge.sim.track import Track


@dataclass(frozen=True)
class CameraModel:
    """The D435i color camera, mounted looking forward on the car, and its depth camera: by
    default depth aligned to color (drawn from the color camera), or with `depth_aligned`
    False the depth camera's own frames, drawn from where it sits (`depth_beside_color_m` to
    the right, its wider field of view), as a D435i delivers them without librealsense's
    alignment; `depth_intrinsics` and `depth_to_color_m` are then its calibration."""

    width: int = D435I_WIDTH
    height: int = D435I_HEIGHT
    vertical_fov_deg: float = 42.0  # the D435i's nominal 69°×42° (square pixels here)
    mount_forward_m: float = 0.10  # ahead of the pose the car model integrates
    mount_height_m: float = 0.15
    pitch_down_deg: float = 5.0
    near_m: float = 0.1
    max_range_m: float = 10.0
    depth_noise_at_1m_m: float = 0.002  # grows with the square of the distance
    hole_fraction: float = 0.005
    foil_depth_missing: float = 0.5  # reflective foil: share of its pixels with no depth
    foil_depth_wrong: float = 0.3  # and with a depth too far (the mirrored scene)
    depth_aligned: bool = True
    depth_vertical_fov_deg: float = 58.0  # the D435i's depth camera (the left imager): 87°×58°
    depth_beside_color_m: float = D435I_COLOR_BESIDE_DEPTH_M[0]

    @property
    def intrinsics(self) -> Intrinsics:
        return self._square(self.vertical_fov_deg)

    @property
    def depth_intrinsics(self) -> Intrinsics:
        return self.intrinsics if self.depth_aligned else self._square(self.depth_vertical_fov_deg)

    @property
    def depth_to_color_m(self) -> tuple:
        """librealsense's depth-to-color extrinsics: rotation (row-major), translation (m)."""
        return tuple(np.eye(3).ravel()), (self.depth_beside_color_m, 0.0, 0.0)

    def depth_to_color_at(self, width: int, height: int, depth_units_m: float = 0.001):
        """`edge.camera.depth_to_color` of this camera at a width × height resolution."""
        return depth_to_color(
            self.depth_intrinsics, self.intrinsics, *self.depth_to_color_m, depth_units_m, (width, height)
        )

    def calibration(self) -> dict:
        """SourceInfo's depth calibration fields, where depth is not aligned to color."""
        if self.depth_aligned:
            return {}
        return {"depth_intrinsics": self.depth_intrinsics, "depth_to_color_m": self.depth_to_color_m}

    def _square(self, vertical_fov_deg: float) -> Intrinsics:
        fy = (self.height / 2) / math.tan(math.radians(vertical_fov_deg) / 2)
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


RENDERERS = ("gl", "tiny")


class World:
    """A pybullet scene of one track in a hall (the track file's, or `hall`), built on entering
    the context. `render(state) -> (rgb uint8 [H, W, 3], depth uint16 [H, W] in mm, 0 = no
    return)`.

    `renderer`: "gl" draws the camera with OpenGL on a headless EGL context (edge.sim.gl_camera,
    several times faster), "tiny" with pybullet's TinyRenderer; where "gl" cannot open a
    context, World says why once and uses "tiny". The LiDAR is ray-cast either way."""

    def __init__(
        self,
        track: Track,
        camera: CameraModel | None = None,
        seed: int = 0,
        hall: Hall | None = None,
        renderer: str = "gl",
    ):
        if renderer not in RENDERERS:
            raise ValueError(f"renderer: {renderer!r} is not one of {', '.join(RENDERERS)}")
        self.track, self.camera = track, camera or CameraModel()
        self.hall = hall or Hall.of(track.extras)
        self.seed = seed
        self.renderer = renderer
        self.client = None
        self._gl = None

    def __enter__(self) -> World:
        """Connects a headless pybullet client and builds the scene."""
        import pybullet

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.rng = np.random.default_rng(self.seed)
        self._build()
        cam = self.camera
        self._projection, self._depth_projection = (
            pybullet.computeProjectionMatrixFOV(
                fov, cam.width / cam.height, cam.near_m, cam.max_range_m * 1.5, physicsClientId=self.client
            )
            for fov in (cam.vertical_fov_deg, cam.depth_vertical_fov_deg)
        )
        if self.renderer == "gl":
            self._open_gl()
        return self

    def _open_gl(self) -> None:
        try:
            from edge.sim.gl_camera import GLCamera

            cam = self.camera
            self._gl = GLCamera(cam.width, cam.height, cam.near_m, cam.max_range_m * 1.5, self._floor_pixels)
        except (ImportError, RuntimeError) as error:
            _say_once(f"edge.sim: the GL renderer is not available ({error}); using pybullet's TinyRenderer")
            self.renderer = "tiny"
            return
        self._gl_uploaded = -1  # how many of geometry's pieces the GL scene holds (render uploads)
        self._gl_moving()

    def __exit__(self, *exc) -> None:
        if self._gl is not None:
            self._gl.close()
            self._gl = None
        if self.client is not None:
            self.p.disconnect(self.client)
            self.client = None

    def _build(self) -> None:
        from edge.sim.gl_camera import SceneGeometry

        self.geometry = SceneGeometry()  # the same scene as triangles, for the GL renderer
        self._floor_pixels = None
        # The hall floor: the track's extent plus a margin (a texture covers it once).
        low, high = self.track.centreline.min(axis=0) - 4.0, self.track.centreline.max(axis=0) + 4.0
        self._floor(low, high)
        self._lighting()
        self._walls()
        self._obstacles()
        self.clutter: list[tuple[np.ndarray, float]] = []  # (centre x, y; radius) of what stands around
        if self.hall.room:
            self._room(low, high)
        self._clutter(low, high)
        self.update(0.0)

    def _floor(self, low: np.ndarray, high: np.ndarray) -> None:
        p, c = self.p, self.client
        centre, half = (low + high) / 2, (high - low) / 2
        floor = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[half[0], half[1], 0.01], rgbaColor=[1, 1, 1, 1], physicsClientId=c
        )
        floor_body = p.createMultiBody(
            baseVisualShapeIndex=floor, basePosition=[centre[0], centre[1], -0.01], physicsClientId=c
        )
        hall = self.hall
        texture = hall.floor or self.track.extras.get("floor", {}).get("texture", "concrete")
        textured = texture != "plain"
        gain = tuple(round(float(v) * hall.floor_shade, 3) for v in hall.floor_rgb)
        colour = (1.0, 1.0, 1.0)  # a texture carries the floor's colour; a plain floor is its own
        if textured:
            texture_id = self._floor_texture(texture, gain)
            p.changeVisualShape(floor_body, -1, textureUniqueId=texture_id, physicsClientId=c)
        else:
            colour = tuple(min(v, 1.0) for v in gain)
            p.changeVisualShape(floor_body, -1, rgbaColor=[*colour, 1], physicsClientId=c)
        self.geometry.box(
            [half[0], half[1], 0.01], (centre[0], centre[1], -0.01), 0.0, colour, floor_body,
            uv_box=(tuple(low), tuple(high)) if textured else None,
        )  # fmt: skip

    def _lighting(self) -> None:
        hall = self.hall
        lights = self.track.extras.get("lights", [])
        position = np.asarray(lights[0]["position"], float) if lights else np.array([3.0, 2.0, 3.0])
        if hall.light_direction is not None:
            position = np.asarray(hall.light_direction, float)
        self.light_direction = (position / np.linalg.norm(position)).tolist()
        self._light = {
            key: value
            for key, value in (("lightAmbientCoeff", hall.ambient), ("lightDiffuseCoeff", hall.diffuse))
            if value is not None
        }
        self._gain = hall.colour_gain

    def _walls(self) -> None:
        """The pipes along both sides (foil where the track says, none at openings) and the
        branches' corridors."""
        hall = self.hall
        wall = self.track.wall or {}
        radius, height = float(wall.get("radius_m", 0.05)), float(wall.get("height_m", 0.25))
        height = hall.wall_height_m or height
        normal = np.stack((-self.track.tangent[:, 1], self.track.tangent[:, 0]), axis=1)
        # Reflective foil: [[s_start, s_end, "left" | "right" | "both"], …] along the centreline.
        foil = self.track.extras.get("foil", [])
        # Intersections and roundabout exits: [[s_start, s_end, side], …] with no wall, and
        # `branches`: corridors leaving there, as wall polylines [[x, y], …].
        openings = self.track.extras.get("openings", [])
        self.foil_bodies: set[int] = set()
        self.pipe_bodies: dict[str, list[int]] = {"left": [], "right": []}
        step = max(int(0.2 / 0.05), 1)  # a pipe segment every ~20 cm
        left, right = [*hall.pipe_rgb, 1], [*(hall.right_pipe_rgb or hall.pipe_rgb), 1]
        for side, name, color in ((1, "left", left), (-1, "right", right)):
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
                striped = hall.pipe_stripe_rgb is not None and int(s // hall.stripe_m) % 2 == 1
                look = [0.85, 0.85, 0.9, 1] if foiled else [*hall.pipe_stripe_rgb, 1] if striped else color
                body = self._body(half, (middle[0], middle[1], height / 2), yaw, look)
                self.pipe_bodies[name].append(body)
                if foiled:
                    self.foil_bodies.add(body)
        for polyline in self.track.extras.get("branches", []):
            points = np.asarray(polyline, float)
            for start, end in zip(points[:-1], points[1:], strict=True):
                half = [float(np.linalg.norm(end - start)) / 2 + 0.01, radius, height / 2]
                middle = (start + end) / 2
                yaw = math.atan2(end[1] - start[1], end[0] - start[0])
                self._body(
                    half, (middle[0], middle[1], height / 2), yaw, [*(hall.branch_rgb or hall.pipe_rgb), 1]
                )

    def _obstacles(self) -> None:
        self.obstacles: list[tuple[np.ndarray, np.ndarray]] = []
        for box in self.track.extras.get("obstacles", []):
            self.add_box(box["position"], box["size"], box.get("color", [0.9, 0.6, 0.1, 1]))
        # Another car: a box driving along the centreline at a lateral offset and a speed.
        self.movers = []
        for mover in self.track.extras.get("dynamic_obstacles", []):
            half = [float(v) / 2 for v in mover.get("size", [0.5, 0.3, 0.2])]
            colour = mover.get("color", [0.1, 0.7, 0.7, 1])
            body = self._body(half, (0, 0, half[2]), 0.0, colour, static=False)
            self.movers.append((body, mover, np.asarray(half[:2]), half, colour))

    def _room(self, low: np.ndarray, high: np.ndarray) -> None:
        """The hall's walls around the floor, with windows (bright panels) on them."""
        hall, rng = self.hall, np.random.default_rng(self.hall.seed)
        height, thickness = hall.room_height_m, 0.1
        size = high - low
        walls = [  # (centre x, y, half extent along the wall, yaw)
            ((low[0] + high[0]) / 2, low[1], size[0] / 2, 0.0),
            ((low[0] + high[0]) / 2, high[1], size[0] / 2, 0.0),
            (low[0], (low[1] + high[1]) / 2, size[1] / 2, math.pi / 2),
            (high[0], (low[1] + high[1]) / 2, size[1] / 2, math.pi / 2),
        ]
        for x, y, half, yaw in walls:
            self._body([half, thickness / 2, height / 2], (x, y, height / 2), yaw, [*hall.room_rgb, 1])
        for _ in range(hall.windows):
            x, y, half, yaw = walls[rng.integers(4)]
            along = rng.uniform(-half + 1.2, half - 1.2) if half > 1.5 else 0.0
            centre = np.array([x, y]) + along * np.array([math.cos(yaw), math.sin(yaw)])
            normal = np.array([-math.sin(yaw), math.cos(yaw)])
            centre = centre + 0.06 * np.sign(np.dot((low + high) / 2 - centre, normal)) * normal  # inside
            bottom, top = rng.uniform(0.6, 1.2), min(height - 0.2, rng.uniform(1.8, 2.8))
            glow = rng.uniform(0.85, 1.0)
            self._body(
                [rng.uniform(0.5, 1.2), 0.02, (top - bottom) / 2],
                (centre[0], centre[1], (top + bottom) / 2),
                yaw,
                [glow, glow, min(1.0, glow + 0.05), 1],
            )

    def _clutter(self, low: np.ndarray, high: np.ndarray) -> None:
        """Furniture-like boxes and people-like standing cylinders on the floor, all at least
        `clearance_m` outside the track's edges (seen by the camera and the LiDAR, never hit)."""
        hall, rng = self.hall, np.random.default_rng(self.hall.seed + 1)
        keep_out = self.track.width_m / 2 + hall.clearance_m
        p, c = self.p, self.client

        def free_spot(radius: float):
            for _ in range(50):
                point = rng.uniform(low + 0.3 + radius, high - 0.3 - radius)
                if np.min(np.linalg.norm(self.track.centreline - point, axis=1)) > keep_out + radius:
                    return point
            return None

        for _ in range(hall.boxes):
            size = rng.uniform([0.3, 0.3, 0.3], [1.4, 0.9, 1.5])
            spot = free_spot(float(np.hypot(size[0], size[1])) / 2)
            if spot is not None:
                colour = [*np.clip(rng.uniform(0.1, 0.9, 3), 0, 1), 1]
                self._body(list(size / 2), (spot[0], spot[1], size[2] / 2), rng.uniform(0, math.pi), colour)
                self.clutter.append((spot, float(np.hypot(size[0], size[1])) / 2))
        for _ in range(hall.people):
            radius, tall = rng.uniform(0.16, 0.24), rng.uniform(1.5, 1.9)
            spot = free_spot(radius)
            if spot is None:
                continue
            colour = [*np.clip(rng.uniform(0.05, 0.85, 3), 0, 1), 1]
            self.clutter.append((spot, radius))
            visual = p.createVisualShape(
                p.GEOM_CYLINDER, radius=radius, length=tall, rgbaColor=colour, physicsClientId=c
            )
            collision = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=tall, physicsClientId=c)
            body = p.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=collision,
                baseVisualShapeIndex=visual,
                basePosition=[spot[0], spot[1], tall / 2],
                physicsClientId=c,
            )
            self.geometry.cylinder(radius, tall, (spot[0], spot[1], tall / 2), colour, body)

    def _floor_texture(self, kind: str, gain=(1.0, 1.0, 1.0)) -> int:
        """A procedural floor (mottled concrete, tiles, carpet, linoleum) times a per-channel
        `gain` (the hall's floor tint and shade), written once as a PNG and loaded."""
        import tempfile

        from PIL import Image

        tag = "" if gain == (1.0, 1.0, 1.0) else "-" + "-".join(f"{v:.3f}" for v in gain)
        path = Path(tempfile.gettempdir()) / f"edge-sim-floor-{kind}{tag}-v1.png"
        if path.exists():  # the same seed makes the same picture: make it once per machine
            self._floor_pixels = np.asarray(Image.open(path).convert("RGB"))
            return self.p.loadTexture(str(path), physicsClientId=self.client)
        rng = np.random.default_rng(7)
        size = 1024
        if kind == "tiles":
            rows, cols = np.mgrid[0:size, 0:size] // 32
            image = np.where((rows + cols) % 2 == 0, 150, 95)[..., None].repeat(3, axis=2).astype(float)
        elif kind == "carpet":  # dark, blue-grey, fine fibre grain and a faint pattern
            rows, cols = np.mgrid[0:size, 0:size]
            pattern = 8 * np.sin(rows / 9.0) * np.sin(cols / 9.0)
            grain = rng.normal(0, 14, (size, size))
            image = np.stack([70 + pattern + grain, 78 + pattern + grain, 96 + pattern + grain], axis=2)
        elif kind == "linoleum":  # light, warm, large soft blotches and sparse flecks
            blotches = np.kron(rng.normal(0, 1, (16, 16)), np.ones((size // 16, size // 16)))
            flecks = 40 * (rng.random((size, size)) < 0.01)
            base = 185 + 10 * blotches - flecks
            image = np.stack([base, base - 8, base - 22], axis=2)
        else:  # concrete: low-frequency blotches plus grain
            blotches = np.kron(rng.normal(0, 1, (64, 64)), np.ones((size // 64, size // 64)))
            image = (150 + 15 * blotches + rng.normal(0, 12, (size, size)))[..., None].repeat(3, axis=2)
        image = image * np.asarray(gain)
        partial = path.with_suffix(f".{os.getpid()}.png")
        self._floor_pixels = np.clip(image, 0, 255).astype(np.uint8)
        Image.fromarray(self._floor_pixels).save(partial)
        partial.replace(path)
        return self.p.loadTexture(str(path), physicsClientId=self.client)

    def _body(self, half_extents, position, yaw: float, color, static: bool = True) -> int:
        """A box that is seen (camera) and hit (LiDAR rays); a static one is drawn by the GL
        renderer from `geometry`, a moving one from its pose each frame."""
        p, c = self.p, self.client
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, rgbaColor=color, physicsClientId=c)
        collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=c)
        body = p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=collision,
            baseVisualShapeIndex=visual,
            basePosition=list(position),
            baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]),
            physicsClientId=c,
        )
        if static:
            self.geometry.box(half_extents, position, yaw, color, body)
        return body

    def add_box(self, position, size, color=(0.9, 0.6, 0.1, 1)) -> None:
        """A box resting on the floor: centre (x, y), size (x, y, z) in metres."""
        half = [float(v) / 2 for v in size]
        self._body(half, (position[0], position[1], half[2]), 0.0, list(color))
        self.obstacles.append((np.asarray(position[:2], float), np.asarray(half[:2])))

    def update(self, time_s: float) -> None:
        """Moves the dynamic obstacles to where they are at `time_s`."""
        self._mover_poses = []
        for body, mover, half, *_ in self.movers:
            s = float(mover.get("start_s", 0.0)) + float(mover.get("speed_m_s", 0.5)) * time_s
            heading = self.track.heading_at(s)
            lateral = float(mover.get("lateral_m", 0.0))
            centre = self.track.point_at(s) + lateral * np.array([-math.sin(heading), math.cos(heading)])
            self.p.resetBasePositionAndOrientation(
                body, [centre[0], centre[1], 0.1], self.p.getQuaternionFromEuler([0, 0, heading]),
                physicsClientId=self.client,
            )  # fmt: skip
            self._mover_poses.append((centre, heading, half))
        if self._gl is not None:
            self._gl_moving()

    def _gl_moving(self) -> None:
        from edge.sim.gl_camera import SceneGeometry

        moving = SceneGeometry()
        for mover, (centre, heading, _) in zip(self.movers, self._mover_poses, strict=True):
            body, _, _, half, colour = mover
            moving.box(half, (centre[0], centre[1], 0.1), heading, colour, body)
        self._gl.set_moving(moving.array())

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

    def view(self, state: CarState, right_m: float = 0.0) -> tuple[list, np.ndarray]:
        """The car camera's view matrix (pybullet's, column-major) and its position; `right_m`:
        of a camera that far to its right (the depth camera)."""
        cam = self.camera
        forward = np.array([math.cos(state.yaw), math.sin(state.yaw)])
        right = np.array([forward[1], -forward[0]])
        at = np.array([state.x, state.y]) + cam.mount_forward_m * forward + right_m * right
        eye = np.array([*at, cam.mount_height_m])
        pitch = math.radians(cam.pitch_down_deg)
        direction = np.array([forward[0] * math.cos(pitch), forward[1] * math.cos(pitch), -math.sin(pitch)])
        view = self.p.computeViewMatrix(
            eye.tolist(), (eye + direction).tolist(), [0, 0, 1], physicsClientId=self.client
        )
        return view, eye

    def render(self, state: CarState) -> tuple[np.ndarray, np.ndarray]:
        cam = self.camera
        rgb, distance, segmentation = self._draw(*self.view(state), self._projection)
        if not cam.depth_aligned:  # the depth camera's own frame, from where it sits
            _, distance, segmentation = self._draw(
                *self.view(state, cam.depth_beside_color_m), self._depth_projection
            )
        if self._gain is not None:  # the camera's exposure and white balance
            rgb = np.clip(rgb * self._gain, 0, 255).astype(np.uint8)
        # The depth camera, in float32 (this is a third of a GL frame): noise growing with the
        # square of the distance, nothing beyond its range, and holes at random pixels.
        distance = distance.astype(np.float32, copy=False)
        noise = self.rng.standard_normal(distance.shape, dtype=np.float32)
        noise *= np.float32(cam.depth_noise_at_1m_m) * distance * distance
        depth_mm = np.rint((distance + noise) * np.float32(1000.0))
        depth_mm[distance > cam.max_range_m] = 0
        holes = self.rng.integers(0, depth_mm.size, self.rng.binomial(depth_mm.size, cam.hole_fraction))
        depth_mm.flat[holes] = 0
        if self.foil_bodies:
            self._foil_depth(depth_mm, segmentation)
        return rgb, np.clip(depth_mm, 0, 65535).astype(np.uint16)

    def _draw(self, view, eye, projection) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(rgb, distance along the optical axis in metres, body ids or None) of one camera."""
        if self._gl is None:
            return self._tiny(view, projection)
        if self._gl_uploaded != len(self.geometry.vertices):  # built, or a box added since
            self._gl.set_scene(self.geometry.array())
            self._gl_uploaded = len(self.geometry.vertices)
        return self._gl.render(
            view, projection, eye, self.light_direction,
            self._light.get("lightAmbientCoeff"), self._light.get("lightDiffuseCoeff"),
            bodies=bool(self.foil_bodies),
        )  # fmt: skip

    def _tiny(self, view, projection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """pybullet's TinyRenderer: (rgb, distance along the optical axis in metres, body ids)."""
        p, cam = self.p, self.camera
        _, _, rgba, depth_buffer, segmentation = p.getCameraImage(
            cam.width,
            cam.height,
            view,
            projection,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=self.light_direction,
            physicsClientId=self.client,
            **self._light,
        )
        rgb = np.ascontiguousarray(np.reshape(rgba, (cam.height, cam.width, 4))[:, :, :3], dtype=np.uint8)
        near, far = cam.near_m, cam.max_range_m * 1.5
        buffer = np.reshape(depth_buffer, (cam.height, cam.width))
        distance = far * near / (far - (far - near) * buffer)
        return rgb, distance, np.reshape(segmentation, (cam.height, cam.width))

    def _foil_depth(self, depth_mm: np.ndarray, segmentation: np.ndarray) -> None:
        """What an active-IR stereo camera (the D435) makes of a mirror-like surface: the
        projector's pattern is reflected away, so the foil itself has no texture to match and
        gives holes; where the two imagers do match, they match the reflected scene, which
        lies behind the mirror: a depth too far. Seen on RealSense cameras in front of glass
        and mirrors (Sensors 22(19):7378, 2022, for the D415; Nature Communications 14:7200,
        2023, Fig. 3, for the D455). Shares per foil pixel: `foil_depth_missing` holes,
        `foil_depth_wrong` too far (1.3-2.5× the true distance), the rest right (crumpled
        foil scatters some light back)."""
        cam = self.camera
        foil = np.isin(segmentation, list(self.foil_bodies))
        if not foil.any():
            return
        draw = self.rng.random(int(foil.sum()))
        values = depth_mm[foil]
        wrong = (draw >= cam.foil_depth_missing) & (draw < cam.foil_depth_missing + cam.foil_depth_wrong)
        values[wrong] *= self.rng.uniform(1.3, 2.5, int(wrong.sum()))
        values[values > cam.max_range_m * 1000.0] = 0
        values[draw < cam.foil_depth_missing] = 0
        depth_mm[foil] = values


_SAID: set[str] = set()


def _say_once(message: str) -> None:
    if message not in _SAID:
        _SAID.add(message)
        print(message, file=sys.stderr, flush=True)
