"""The test hall in pybullet (headless, CPU rendering) with the car's sensors: the scene
(edge.sim.scene), an RGB-D camera modelled on the D435i mounted on the car
(edge.sim.camera_model), a 2-D LiDAR (edge.sim.lidar) and a ceiling camera (edge.sim.overhead)."""

from __future__ import annotations

import math
import sys

import numpy as np

from edge.sim.camera_model import CameraModel
from edge.sim.car import CarState
from edge.sim.hall import Hall
from edge.sim.lidar import LidarModel
from edge.sim.track import Track

RENDERERS = ("gl", "tiny")


class World:
    """A pybullet scene of one track in a hall (the track file's, or `hall`), built on entering
    the context. `render(state) -> (rgb uint8 [H, W, 3], depth uint16 [H, W] in mm, 0 = no
    return)`; what was built is `scene` (edge.sim.scene.Scene).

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
        self._overhead = None

    def __enter__(self) -> World:
        """Connects a headless pybullet client and builds the scene."""
        import pybullet

        from edge.sim.scene import build_scene

        self.p = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.rng = np.random.default_rng(self.seed)
        self.scene = build_scene(pybullet, self.client, self.track, self.hall)
        self.update(0.0)
        cam = self.camera
        self._projection, self._depth_projection = (
            pybullet.computeProjectionMatrixFOV(
                fov, cam.width / cam.height, cam.near_m, cam.far_m, physicsClientId=self.client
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
            self._gl = GLCamera(cam.width, cam.height, cam.near_m, cam.far_m, self.scene.floor_pixels)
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

    def add_box(self, position, size, color=(0.9, 0.6, 0.1, 1)) -> None:
        """A box resting on the floor: centre (x, y), size (x, y, z) in metres."""
        self.scene.add_box(position, size, color)

    def update(self, time_s: float) -> None:
        """Moves the dynamic obstacles to where they are at `time_s`."""
        self._mover_poses = []
        for body, mover, half, *_ in self.scene.movers:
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
        for mover, (centre, heading, _) in zip(self.scene.movers, self._mover_poses, strict=True):
            body, _, _, half, colour = mover
            moving.box(half, (centre[0], centre[1], 0.1), heading, colour, body)
        self._gl.set_moving(moving.array())

    def hits_obstacle(self, x: float, y: float, radius_m: float) -> bool:
        """Whether a circle of `radius_m` around (x, y) touches a box obstacle, still or moving."""
        boxes = [(centre, 0.0, half) for centre, half in self.scene.obstacles] + self._mover_poses
        for centre, heading, half in boxes:
            dx, dy = x - centre[0], y - centre[1]
            cos, sin = math.cos(heading), math.sin(heading)
            local = np.array([dx * cos + dy * sin, -dx * sin + dy * cos])
            nearest = np.clip(local, -half, half)
            if np.hypot(*(local - nearest)) < radius_m:
                return True
        return False

    def lidar(self, state: CarState, lidar: LidarModel | None = None) -> np.ndarray:
        """Ranges [beams] in metres (inf = no return) of a 2-D LiDAR on the car."""
        return (lidar or LidarModel()).scan(self.p, self.client, state, self.scene.foil_bodies, self.rng)

    def overhead(self, state: CarState, width: int = 640, height: int = 480, height_m: float = 30.0):
        """A ceiling camera's picture of the whole hall with the car drawn as a red box:
        (rgb uint8 [height, width, 3], world→pixel function); edge.sim.overhead."""
        if self._overhead is None:
            from edge.sim.overhead import Overhead

            self._overhead = Overhead(self.scene)
        return self._overhead.draw(state, width, height, height_m)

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
        cam, scene = self.camera, self.scene
        rgb, distance, segmentation = self._draw(*self.view(state), self._projection)
        if not cam.depth_aligned:  # the depth camera's own frame, from where it sits
            _, distance, segmentation = self._draw(
                *self.view(state, cam.depth_beside_color_m), self._depth_projection
            )
        if scene.gain is not None:  # the camera's exposure and white balance
            rgb = np.clip(rgb * scene.gain, 0, 255).astype(np.uint8)
        return rgb, cam.depth_mm(distance, segmentation, scene.foil_bodies, self.rng)

    def _draw(self, view, eye, projection) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(rgb, distance along the optical axis in metres, body ids or None) of one camera."""
        if self._gl is None:
            return self._tiny(view, projection)
        geometry = self.scene.geometry
        if self._gl_uploaded != len(geometry.vertices):  # built, or a box added since
            self._gl.set_scene(geometry.array())
            self._gl_uploaded = len(geometry.vertices)
        return self._gl.render(
            view, projection, eye, self.scene.light_direction,
            self.scene.light.get("lightAmbientCoeff"), self.scene.light.get("lightDiffuseCoeff"),
            bodies=bool(self.scene.foil_bodies),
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
            lightDirection=self.scene.light_direction,
            physicsClientId=self.client,
            **self.scene.light,
        )
        rgb = np.ascontiguousarray(np.reshape(rgba, (cam.height, cam.width, 4))[:, :, :3], dtype=np.uint8)
        near, far = cam.near_m, cam.far_m
        buffer = np.reshape(depth_buffer, (cam.height, cam.width))
        distance = far * near / (far - (far - near) * buffer)
        return rgb, distance, np.reshape(segmentation, (cam.height, cam.width))


_SAID: set[str] = set()


def _say_once(message: str) -> None:
    if message not in _SAID:
        _SAID.add(message)
        print(message, file=sys.stderr, flush=True)
