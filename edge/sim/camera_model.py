"""The D435i as the simulator draws it: where it sits on the car, the fields of view of its color
and depth cameras, and what its depth gets wrong (noise growing with distance, holes, nothing
beyond its range, reflective foil)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.camera import (
    D435I_COLOR_BESIDE_DEPTH_M,
    D435I_COLOR_FOV_DEG,
    D435I_DEPTH_FOV_DEG,
    D435I_HEIGHT,
    D435I_WIDTH,
    Intrinsics,
    depth_to_color,
)


@dataclass(frozen=True)
class CameraModel:
    """The D435i color camera, mounted looking forward on the car, and its depth camera: by
    default depth aligned to color (drawn from the color camera), or with `depth_aligned`
    False the depth camera's own frames, drawn from where it sits (`depth_beside_color_m` to
    the right, its wider field of view), as a D435i delivers them without librealsense's
    alignment; `depth_intrinsics` and `depth_to_color_m` are then its calibration."""

    width: int = D435I_WIDTH
    height: int = D435I_HEIGHT
    # The D435i's nominal vertical field of view, drawn with square pixels: fx = fy, so the
    # horizontal one is a little narrower than its nominal (the car's own camera is calibrated).
    vertical_fov_deg: float = D435I_COLOR_FOV_DEG[1]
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
    depth_vertical_fov_deg: float = D435I_DEPTH_FOV_DEG[1]  # the depth camera (the left imager)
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

    @property
    def far_m(self) -> float:
        """The renderers' far plane: past the depth camera's range."""
        return self.max_range_m * 1.5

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

    def depth_mm(
        self, distance: np.ndarray, segmentation, foil_bodies: set[int], rng: np.random.Generator
    ) -> np.ndarray:
        """The depth camera's frame (uint16 mm, 0 = no return) of the true distance along the
        optical axis (metres): in float32 (this is a third of a GL frame), noise growing with
        the square of the distance, nothing beyond its range, holes at random pixels, and what
        reflective foil (`foil_bodies`, the body under each pixel in `segmentation`) does."""
        distance = distance.astype(np.float32, copy=False)
        noise = rng.standard_normal(distance.shape, dtype=np.float32)
        noise *= np.float32(self.depth_noise_at_1m_m) * distance * distance
        depth_mm = np.rint((distance + noise) * np.float32(1000.0))
        depth_mm[distance > self.max_range_m] = 0
        holes = rng.integers(0, depth_mm.size, rng.binomial(depth_mm.size, self.hole_fraction))
        depth_mm.flat[holes] = 0
        if foil_bodies:
            self._foil(depth_mm, segmentation, foil_bodies, rng)
        return np.clip(depth_mm, 0, 65535).astype(np.uint16)

    def _foil(self, depth_mm: np.ndarray, segmentation, foil_bodies: set[int], rng) -> None:
        """What an active-IR stereo camera (the D435) makes of a mirror-like surface: the
        projector's pattern is reflected away, so the foil itself has no texture to match and
        gives holes; where the two imagers do match, they match the reflected scene, which
        lies behind the mirror: a depth too far. Seen on RealSense cameras in front of glass
        and mirrors (Sensors 22(19):7378, 2022, for the D415; Nature Communications 14:7200,
        2023, Fig. 3, for the D455). Shares per foil pixel: `foil_depth_missing` holes,
        `foil_depth_wrong` too far (1.3-2.5× the true distance), the rest right (crumpled
        foil scatters some light back)."""
        foil = np.isin(segmentation, list(foil_bodies))
        if not foil.any():
            return
        draw = rng.random(int(foil.sum()))
        values = depth_mm[foil]
        wrong = (draw >= self.foil_depth_missing) & (draw < self.foil_depth_missing + self.foil_depth_wrong)
        values[wrong] *= rng.uniform(1.3, 2.5, int(wrong.sum()))
        values[values > self.max_range_m * 1000.0] = 0
        values[draw < self.foil_depth_missing] = 0
        depth_mm[foil] = values
