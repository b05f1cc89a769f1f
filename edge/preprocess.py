"""Frame preprocessing, torch-free: the one definition of what a model sees.

Raw camera frames (RGB8 and Z16 depth) are downscaled by an integer factor with an
antialiasing Lanczos-3 filter whose coefficients are Pillow's (`Image.resize(..., LANCZOS)`):
for each output pixel a window of 3·factor input pixels on each side, clipped at the image
border and renormalized. RGB is rounded back to 8 bits. Depth is filtered as a normalized
convolution over valid pixels only (0 = no data stays out of the average), rounded to the
camera's units, and becomes 0 where less than half of the filter weight saw valid depth.

The dataset builder uses the numpy functions here; the exported ONNX graph runs the same
weight matrices (`lanczos_weights`), and a test holds the two together.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

LANCZOS_LOBES = 3
# Below this share of filter weight on valid depth, an output depth pixel is "no data".
DEPTH_VALID_WEIGHT = 0.5


def _lanczos(x: np.ndarray) -> np.ndarray:
    x = np.abs(x)
    return np.where(x < LANCZOS_LOBES, np.sinc(x) * np.sinc(x / LANCZOS_LOBES), 0.0)


def lanczos_weights(in_size: int, out_size: int) -> np.ndarray:
    """Resampling matrix [out_size, in_size] (float64): Pillow's Lanczos-3 coefficients."""
    scale = in_size / out_size
    filter_scale = max(scale, 1.0)
    support = LANCZOS_LOBES * filter_scale
    weights = np.zeros((out_size, in_size))
    for i in range(out_size):
        center = (i + 0.5) * scale
        first = max(int(center - support + 0.5), 0)
        last = min(int(center + support + 0.5), in_size)
        taps = _lanczos((np.arange(first, last) - center + 0.5) / filter_scale)
        weights[i, first:last] = taps / taps.sum()
    return weights


@dataclass(frozen=True)
class FrameSpec:
    """What the camera delivers and how it becomes model input."""

    raw_width: int = 848
    raw_height: int = 480
    downscale: int = 4
    depth_units_m: float = 0.001
    depth_aligned_to_color: bool = True

    def __post_init__(self) -> None:
        if self.downscale < 1:
            raise ValueError(f"downscale: must be a whole number ≥ 1, got {self.downscale}")
        if self.raw_width % self.downscale or self.raw_height % self.downscale:
            raise ValueError(
                f"downscale: {self.raw_width}x{self.raw_height} is not divisible by "
                f"{self.downscale}; choose a factor that divides both sides"
            )
        if not self.depth_units_m > 0:
            raise ValueError(f"depth_units_m: must be positive, got {self.depth_units_m}")

    @property
    def model_width(self) -> int:
        return self.raw_width // self.downscale

    @property
    def model_height(self) -> int:
        return self.raw_height // self.downscale

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> FrameSpec:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"frame spec: unknown keys {', '.join(unknown)}")
        return cls(**data)


@lru_cache(maxsize=16)
def _weights_float32(in_size: int, out_size: int) -> np.ndarray:
    weights = lanczos_weights(in_size, out_size).astype(np.float32)
    weights.flags.writeable = False
    return weights


def _resample(image: np.ndarray, factor: int, axis: int) -> np.ndarray:
    """Lanczos downscale of a float32 image [H, W, ...] by `factor` along `axis` (0 or 1)."""
    size = image.shape[axis]
    weights = _weights_float32(size, size // factor)
    return np.moveaxis(np.tensordot(weights, image, axes=([1], [axis])), 0, axis)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255)


def downscale_rgb(rgb: np.ndarray, factor: int) -> np.ndarray:
    """uint8 RGB [H, W, 3] → uint8 [H/factor, W/factor, 3].

    Like Pillow: the horizontal pass first, rounded and clipped to 8 bits, then the vertical.
    """
    _check(rgb, np.uint8, 3, "rgb")
    horizontal = _to_uint8(_resample(rgb.astype(np.float32), factor, axis=1))
    return _to_uint8(_resample(horizontal, factor, axis=0)).astype(np.uint8)


def downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """uint16 depth [H, W] in camera units (0 = no data) → uint16 [H/factor, W/factor]."""
    _check(depth, np.uint16, 2, "depth")
    depth = depth.astype(np.float32)
    valid = (depth > 0).astype(np.float32)
    # Linear, so the order of the passes does not matter; the graph runs the vertical first.
    weight = _resample(_resample(valid, factor, axis=0), factor, axis=1)
    total = _resample(_resample(depth * valid, factor, axis=0), factor, axis=1)
    usable = weight >= DEPTH_VALID_WEIGHT
    out = np.where(usable, total / np.where(usable, weight, 1.0), 0.0)
    return np.clip(np.rint(out), 0, 65535).astype(np.uint16)


def model_input(rgb_small: np.ndarray, depth_small: np.ndarray | None, depth_units_m: float) -> np.ndarray:
    """Downscaled uint8 RGB and uint16 depth → float32 [C, h, w]: RGB/255, then depth in metres."""
    channels = [np.moveaxis(rgb_small.astype(np.float32) / 255.0, -1, 0)]
    if depth_small is not None:
        channels.append(depth_small.astype(np.float32)[None] * np.float32(depth_units_m))
    return np.concatenate(channels, axis=0)


def preprocess(rgb: np.ndarray, depth: np.ndarray | None, spec: FrameSpec) -> np.ndarray:
    """Raw frames → the float32 [C, h, w] model input, as the exported graph computes it."""
    depth_small = None if depth is None else downscale_depth(depth, spec.downscale)
    return model_input(downscale_rgb(rgb, spec.downscale), depth_small, spec.depth_units_m)


def _check(array: np.ndarray, dtype: type, dims: int, name: str) -> None:
    if array.dtype != dtype or array.ndim != dims:
        raise ValueError(
            f"{name}: expected a {np.dtype(dtype).name} array with {dims} dimensions, "
            f"got {array.dtype} with shape {array.shape}"
        )
