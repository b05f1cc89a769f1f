"""Synthetic RGB-D framesets for checks without a camera (export parity, verify, tests).

A textured scene that changes from frame to frame, and depth of a tilted floor with wall-like
steps and holes (0 = no data), in the camera's units.
"""

from __future__ import annotations

import numpy as np

from edge.preprocess import FrameSpec


def synthetic_frames(spec: FrameSpec, count: int, seed: int = 0):
    """Yields `count` pairs (rgb uint8 [H, W, 3], depth uint16 [H, W]), all different."""
    rng = np.random.default_rng(seed)
    height, width = spec.raw_height, spec.raw_width
    rows = np.arange(height, dtype=np.float32)[:, None]
    cols = np.arange(width, dtype=np.float32)[None, :]
    # Noise fields drawn once and shifted per frame: frames differ, generation stays cheap.
    color_noise = rng.normal(0, 10, (height, width, 3)).astype(np.float32)
    depth_noise = rng.normal(0, 0.01, (height, width)).astype(np.float32)
    blocks = (np.arange(height)[:, None] // 16, np.arange(width)[None, :] // 16)
    for index in range(count):
        shift = 7.0 * index
        red = np.broadcast_to(128 + 100 * np.sin((cols + shift) / 23.0), (height, width))
        green = np.broadcast_to(128 + 90 * np.cos((rows - shift) / 31.0), (height, width))
        blue = ((cols // 40 + rows // 40 + index) % 2) * 160 + 40
        rgb = np.stack((red, green, blue), axis=-1) + np.roll(color_noise, 13 * index, axis=1)
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
        # Floor from 4 m at the top to 0.4 m at the bottom, a wall block, noise, holes.
        depth_m = 4.0 - 3.6 * rows / (height - 1) + 0.05 * np.sin((cols + shift) / 50.0)
        wall = (cols > width * (0.6 + (0.01 * index) % 0.2)) & (rows < height * 0.7)
        depth_m = np.where(wall, 1.2, depth_m) + np.roll(depth_noise, 11 * index, axis=0)
        depth = np.clip(depth_m / spec.depth_units_m, 1, 65535).astype(np.uint16)
        holes = rng.random((-(-height // 16), -(-width // 16))) < 0.08
        depth[holes[blocks]] = 0
        yield rgb, depth
