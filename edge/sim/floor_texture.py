"""The hall's procedural floors (mottled concrete, tiles, carpet, linoleum), made once per
machine as PNGs for pybullet's renderer and the GL one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def floor_texture(kind: str, gain=(1.0, 1.0, 1.0)) -> tuple[Path, np.ndarray]:
    """(the PNG's path, its pixels uint8 [1024, 1024, 3]) of the floor `kind` times a
    per-channel `gain` (the hall's floor tint and shade)."""
    from PIL import Image

    tag = "" if gain == (1.0, 1.0, 1.0) else "-" + "-".join(f"{v:.3f}" for v in gain)
    path = Path(tempfile.gettempdir()) / f"edge-sim-floor-{kind}{tag}-v1.png"
    if path.exists():  # the same seed makes the same picture: make it once per machine
        return path, np.asarray(Image.open(path).convert("RGB"))
    pixels = np.clip(_pattern(kind) * np.asarray(gain), 0, 255).astype(np.uint8)
    partial = path.with_suffix(f".{os.getpid()}.png")  # another process may be writing it too
    Image.fromarray(pixels).save(partial)
    partial.replace(path)
    return path, pixels


def _pattern(kind: str, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(7)
    if kind == "tiles":
        rows, cols = np.mgrid[0:size, 0:size] // 32
        return np.where((rows + cols) % 2 == 0, 150, 95)[..., None].repeat(3, axis=2).astype(float)
    if kind == "carpet":  # dark, blue-grey, fine fibre grain and a faint pattern
        rows, cols = np.mgrid[0:size, 0:size]
        pattern = 8 * np.sin(rows / 9.0) * np.sin(cols / 9.0)
        grain = rng.normal(0, 14, (size, size))
        return np.stack([70 + pattern + grain, 78 + pattern + grain, 96 + pattern + grain], axis=2)
    if kind == "linoleum":  # light, warm, large soft blotches and sparse flecks
        blotches = np.kron(rng.normal(0, 1, (16, 16)), np.ones((size // 16, size // 16)))
        flecks = 40 * (rng.random((size, size)) < 0.01)
        base = 185 + 10 * blotches - flecks
        return np.stack([base, base - 8, base - 22], axis=2)
    # concrete: low-frequency blotches plus grain
    blotches = np.kron(rng.normal(0, 1, (64, 64)), np.ones((size // 64, size // 64)))
    return (150 + 15 * blotches + rng.normal(0, 12, (size, size)))[..., None].repeat(3, axis=2)
