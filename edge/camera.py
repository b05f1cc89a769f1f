"""Camera intrinsics, torch-free (the runtime and the dataset builder use them too)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of `width` × `height` pixels (pixel centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"intrinsics: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera seen through an image resized to `width` × `height`."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float) -> Intrinsics:
        """An ideal camera with the principal point in the image centre."""
        fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        fy = (height / 2) / math.tan(math.radians(vfov_deg) / 2)
        return cls(width, height, fx, fy, (width - 1) / 2, (height - 1) / 2)

    def matrix(self) -> np.ndarray:
        """K, float64 [3, 3]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Intrinsics:
        try:
            return cls(**{key: data[key] for key in ("width", "height", "fx", "fy", "cx", "cy")})
        except KeyError as missing:
            raise ValueError(f"intrinsics: missing key {missing}") from None


def depth_to_color(
    depth: Intrinsics,
    color: Intrinsics,
    rotation,
    translation_m,
    depth_units_m: float,
    at: tuple[int, int] | None = None,
) -> np.ndarray:
    """The map from a depth pixel to the color camera, float32 [3, 4] = [K_c R K_d⁻¹ | K_c t / units]:
    a depth pixel (u, v) with depth z (the camera's units) lands at (a / c, b / c) in the color
    image with depth c, where (a, b, c) = z · M (u, v, 1) + k. `depth` and `color` are the
    intrinsics of the two images, scaled to the (width, height) the map works on when `at` is
    given (model resolution for `edge.preprocess.align_depth`); `rotation` [3, 3] and
    `translation_m` [3] take a point from the depth camera's frame to the color camera's
    (librealsense's extrinsics, row-major)."""
    if at is not None:
        depth, color = depth.scaled(*at), color.scaled(*at)
    rotation = np.asarray(rotation, np.float64).reshape(3, 3)
    translation = np.asarray(translation_m, np.float64).reshape(3)
    if not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
        raise ValueError("extrinsics: rotation and translation must be finite")
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4):
        raise ValueError("extrinsics: the rotation is not orthonormal")
    k_color = color.matrix()
    m = k_color @ rotation @ np.linalg.inv(depth.matrix())
    k = k_color @ translation / depth_units_m
    return np.concatenate([m, k[:, None]], axis=1).astype(np.float32)


# The D435i's color mode the paper streams (and every default here: the camera, the simulator,
# the frames of untrained models): its one owner.
D435I_WIDTH, D435I_HEIGHT = 848, 480
# The D435i's nominal fields of view (horizontal, vertical degrees): its color camera and its
# depth camera (the left imager); the simulator draws both from them.
D435I_COLOR_FOV_DEG = (69.0, 42.0)
D435I_DEPTH_FOV_DEG = (87.0, 58.0)
# The D435i color camera in that mode from its nominal field of view: for examples, tests and
# untrained models. Trained models take the intrinsics of their own camera.
D435I_NOMINAL = Intrinsics.from_fov(D435I_WIDTH, D435I_HEIGHT, *D435I_COLOR_FOV_DEG)
# The D435i's depth camera and the color camera about 15 mm beside it: a stand-in calibration
# for synthetic frames, parity checks and benchmarks of models that align depth at model
# resolution. On the car the camera's own calibration is used.
D435I_DEPTH_NOMINAL = Intrinsics.from_fov(D435I_WIDTH, D435I_HEIGHT, *D435I_DEPTH_FOV_DEG)
D435I_COLOR_BESIDE_DEPTH_M = (0.015, 0.0, 0.0)


def nominal_depth_to_color(width: int, height: int, depth_units_m: float) -> np.ndarray:
    """`depth_to_color` of the nominal D435i at a width × height resolution."""
    nominal = (D435I_DEPTH_NOMINAL, D435I_NOMINAL, np.eye(3), D435I_COLOR_BESIDE_DEPTH_M)
    return depth_to_color(*nominal, depth_units_m, (width, height))
