"""The test hall built in pybullet and, the same, as triangles for the GL renderer: the floor,
the light, the pipes along both track edges (foil where the track says, none at openings), the
branches' corridors, boxes and other cars on the track, the room around it (edge.sim.hall) and
the things standing in it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.sim.floor_texture import floor_texture
from edge.sim.gl_camera import SceneGeometry
from edge.sim.hall import Hall
from edge.sim.track import Track


@dataclass
class Scene:
    """What was built, in pybullet (`p`, its `client`) and in `geometry` (the static scene as
    triangles; a moving body is drawn from its pose each frame)."""

    p: Any
    client: int
    track: Track
    hall: Hall
    geometry: SceneGeometry = field(default_factory=SceneGeometry)
    floor_pixels: np.ndarray | None = None
    light_direction: list = field(default_factory=list)  # towards the light
    light: dict = field(default_factory=dict)  # TinyRenderer's coefficients the hall sets
    gain: Any = None  # the camera's exposure and white balance (the hall's), or None
    foil_bodies: set[int] = field(default_factory=set)
    pipe_bodies: dict[str, list[int]] = field(default_factory=lambda: {"left": [], "right": []})
    obstacles: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # centre, half size
    movers: list = field(default_factory=list)  # (body, its track entry, half footprint, half, colour)
    clutter: list[tuple[np.ndarray, float]] = field(default_factory=list)  # centre x, y; radius

    def body(self, half_extents, position, yaw: float, color, static: bool = True) -> int:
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
        self.body(half, (position[0], position[1], half[2]), 0.0, list(color))
        self.obstacles.append((np.asarray(position[:2], float), np.asarray(half[:2])))


def build_scene(p, client: int, track: Track, hall: Hall) -> Scene:
    """The hall of `track` in pybullet's `client`."""
    scene = Scene(p, client, track, hall)
    # The hall floor: the track's extent plus a margin (a texture covers it once).
    low, high = track.centreline.min(axis=0) - 4.0, track.centreline.max(axis=0) + 4.0
    _floor(scene, low, high)
    _lighting(scene)
    _walls(scene)
    _obstacles(scene)
    if hall.room:
        _room(scene, low, high)
    _clutter(scene, low, high)
    return scene


def _floor(scene: Scene, low: np.ndarray, high: np.ndarray) -> None:
    p, c, hall = scene.p, scene.client, scene.hall
    centre, half = (low + high) / 2, (high - low) / 2
    floor = p.createVisualShape(
        p.GEOM_BOX, halfExtents=[half[0], half[1], 0.01], rgbaColor=[1, 1, 1, 1], physicsClientId=c
    )
    floor_body = p.createMultiBody(
        baseVisualShapeIndex=floor, basePosition=[centre[0], centre[1], -0.01], physicsClientId=c
    )
    texture = hall.floor or scene.track.extras.get("floor", {}).get("texture", "concrete")
    textured = texture != "plain"
    gain = tuple(round(float(v) * hall.floor_shade, 3) for v in hall.floor_rgb)
    colour = (1.0, 1.0, 1.0)  # a texture carries the floor's colour; a plain floor is its own
    if textured:
        path, scene.floor_pixels = floor_texture(texture, gain)
        texture_id = p.loadTexture(str(path), physicsClientId=c)
        p.changeVisualShape(floor_body, -1, textureUniqueId=texture_id, physicsClientId=c)
    else:
        colour = tuple(min(v, 1.0) for v in gain)
        p.changeVisualShape(floor_body, -1, rgbaColor=[*colour, 1], physicsClientId=c)
    scene.geometry.box(
        [half[0], half[1], 0.01], (centre[0], centre[1], -0.01), 0.0, colour, floor_body,
        uv_box=(tuple(low), tuple(high)) if textured else None,
    )  # fmt: skip


def _lighting(scene: Scene) -> None:
    hall = scene.hall
    lights = scene.track.extras.get("lights", [])
    position = np.asarray(lights[0]["position"], float) if lights else np.array([3.0, 2.0, 3.0])
    if hall.light_direction is not None:
        position = np.asarray(hall.light_direction, float)
    scene.light_direction = (position / np.linalg.norm(position)).tolist()
    scene.light = {
        key: value
        for key, value in (("lightAmbientCoeff", hall.ambient), ("lightDiffuseCoeff", hall.diffuse))
        if value is not None
    }
    scene.gain = hall.colour_gain


def _walls(scene: Scene) -> None:
    """The pipes along both sides (foil where the track says, none at openings) and the
    branches' corridors."""
    track, hall = scene.track, scene.hall
    wall = track.wall or {}
    radius, height = float(wall.get("radius_m", 0.05)), float(wall.get("height_m", 0.25))
    height = hall.wall_height_m or height
    normal = np.stack((-track.tangent[:, 1], track.tangent[:, 0]), axis=1)
    # Reflective foil: [[s_start, s_end, "left" | "right" | "both"], …] along the centreline.
    foil = track.extras.get("foil", [])
    # Intersections and roundabout exits: [[s_start, s_end, side], …] with no wall, and
    # `branches`: corridors leaving there, as wall polylines [[x, y], …].
    openings = track.extras.get("openings", [])
    step = max(int(0.2 / 0.05), 1)  # a pipe segment every ~20 cm
    left, right = [*hall.pipe_rgb, 1], [*(hall.right_pipe_rgb or hall.pipe_rgb), 1]
    for side, name, color in ((1, "left", left), (-1, "right", right)):
        edge = track.centreline + side * (track.width_m / 2 + radius) * normal
        for index in range(0, len(edge), step):
            start, end = edge[index], edge[(index + step) % len(edge)]
            s = track.s[index]
            if any(a <= s <= b and where in (name, "both") for a, b, where in openings):
                continue  # a branch leaves the track here: no wall
            foiled = any(a <= s <= b and where in (name, "both") for a, b, where in foil)
            striped = hall.pipe_stripe_rgb is not None and int(s // hall.stripe_m) % 2 == 1
            look = [0.85, 0.85, 0.9, 1] if foiled else [*hall.pipe_stripe_rgb, 1] if striped else color
            body = _pipe(scene, start, end, radius, height, look)
            scene.pipe_bodies[name].append(body)
            if foiled:
                scene.foil_bodies.add(body)
    for polyline in track.extras.get("branches", []):
        points = np.asarray(polyline, float)
        for start, end in zip(points[:-1], points[1:], strict=True):
            _pipe(scene, start, end, radius, height, [*(hall.branch_rgb or hall.pipe_rgb), 1])


def _pipe(scene: Scene, start, end, radius: float, height: float, look) -> int:
    """A wall segment from `start` to `end` (x, y)."""
    half = [float(np.linalg.norm(end - start)) / 2 + 0.01, radius, height / 2]
    middle = (start + end) / 2
    yaw = math.atan2(end[1] - start[1], end[0] - start[0])
    return scene.body(half, (middle[0], middle[1], height / 2), yaw, look)


def _obstacles(scene: Scene) -> None:
    for box in scene.track.extras.get("obstacles", []):
        scene.add_box(box["position"], box["size"], box.get("color", [0.9, 0.6, 0.1, 1]))
    # Another car: a box driving along the centreline at a lateral offset and a speed.
    for mover in scene.track.extras.get("dynamic_obstacles", []):
        half = [float(v) / 2 for v in mover.get("size", [0.5, 0.3, 0.2])]
        colour = mover.get("color", [0.1, 0.7, 0.7, 1])
        body = scene.body(half, (0, 0, half[2]), 0.0, colour, static=False)
        scene.movers.append((body, mover, np.asarray(half[:2]), half, colour))


def _room(scene: Scene, low: np.ndarray, high: np.ndarray) -> None:
    """The hall's walls around the floor, with windows (bright panels) on them."""
    hall, rng = scene.hall, np.random.default_rng(scene.hall.seed)
    height, thickness = hall.room_height_m, 0.1
    size = high - low
    walls = [  # (centre x, y, half extent along the wall, yaw)
        ((low[0] + high[0]) / 2, low[1], size[0] / 2, 0.0),
        ((low[0] + high[0]) / 2, high[1], size[0] / 2, 0.0),
        (low[0], (low[1] + high[1]) / 2, size[1] / 2, math.pi / 2),
        (high[0], (low[1] + high[1]) / 2, size[1] / 2, math.pi / 2),
    ]
    for x, y, half, yaw in walls:
        scene.body([half, thickness / 2, height / 2], (x, y, height / 2), yaw, [*hall.room_rgb, 1])
    for _ in range(hall.windows):
        x, y, half, yaw = walls[rng.integers(4)]
        along = rng.uniform(-half + 1.2, half - 1.2) if half > 1.5 else 0.0
        centre = np.array([x, y]) + along * np.array([math.cos(yaw), math.sin(yaw)])
        normal = np.array([-math.sin(yaw), math.cos(yaw)])
        centre = centre + 0.06 * np.sign(np.dot((low + high) / 2 - centre, normal)) * normal  # inside
        bottom, top = rng.uniform(0.6, 1.2), min(height - 0.2, rng.uniform(1.8, 2.8))
        glow = rng.uniform(0.85, 1.0)
        scene.body(
            [rng.uniform(0.5, 1.2), 0.02, (top - bottom) / 2],
            (centre[0], centre[1], (top + bottom) / 2),
            yaw,
            [glow, glow, min(1.0, glow + 0.05), 1],
        )


def _clutter(scene: Scene, low: np.ndarray, high: np.ndarray) -> None:
    """Furniture-like boxes and people-like standing cylinders on the floor, all at least
    `clearance_m` outside the track's edges (seen by the camera and the LiDAR, never hit)."""
    hall, rng = scene.hall, np.random.default_rng(scene.hall.seed + 1)
    keep_out = scene.track.width_m / 2 + hall.clearance_m

    def free_spot(radius: float):
        for _ in range(50):
            point = rng.uniform(low + 0.3 + radius, high - 0.3 - radius)
            if np.min(np.linalg.norm(scene.track.centreline - point, axis=1)) > keep_out + radius:
                return point
        return None

    for _ in range(hall.boxes):
        size = rng.uniform([0.3, 0.3, 0.3], [1.4, 0.9, 1.5])
        spot = free_spot(float(np.hypot(size[0], size[1])) / 2)
        if spot is not None:
            colour = [*np.clip(rng.uniform(0.1, 0.9, 3), 0, 1), 1]
            scene.body(list(size / 2), (spot[0], spot[1], size[2] / 2), rng.uniform(0, math.pi), colour)
            scene.clutter.append((spot, float(np.hypot(size[0], size[1])) / 2))
    for _ in range(hall.people):
        radius, tall = rng.uniform(0.16, 0.24), rng.uniform(1.5, 1.9)
        spot = free_spot(radius)
        if spot is None:
            continue
        colour = [*np.clip(rng.uniform(0.05, 0.85, 3), 0, 1), 1]
        scene.clutter.append((spot, radius))
        _person(scene, spot, radius, tall, colour)


def _person(scene: Scene, spot, radius: float, tall: float, colour) -> None:
    p, c = scene.p, scene.client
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
    scene.geometry.cylinder(radius, tall, (spot[0], spot[1], tall / 2), colour, body)
