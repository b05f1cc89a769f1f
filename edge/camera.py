"""Camera intrinsics, torch-free (the runtime and the dataset builder use them too)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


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

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Intrinsics:
        try:
            return cls(**{key: data[key] for key in ("width", "height", "fx", "fy", "cx", "cy")})
        except KeyError as missing:
            raise ValueError(f"intrinsics: missing key {missing}") from None


# The D435i color camera at 848×480 from its nominal field of view (69°×42°): for examples,
# tests and untrained models. Trained models take the intrinsics of their own camera.
D435I_NOMINAL = Intrinsics.from_fov(848, 480, 69.0, 42.0)
