"""ZACN geometric offsets against the geometry, computed here pixel by pixel."""

from __future__ import annotations

import numpy as np
import torch

from edge.camera import Intrinsics
from edge.models.zacn import zacn_offsets

MAP = Intrinsics(width=16, height=5, fx=12.0, fy=11.0, cx=7.3, cy=2.1)


def plane_depth(a: float, b: float, d: float, camera: Intrinsics) -> np.ndarray:
    """Depth of the plane aX + bY + Z + d = 0 seen at every pixel of `camera`."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    x_ray, y_ray = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    return -d / (a * x_ray + b * y_ray + 1)


def expected_offsets(depth: np.ndarray, a: float, b: float, camera: Intrinsics) -> np.ndarray:
    """DESIGN §2 step by step with the known plane: axes, step, kernel points, projection."""
    height, width = depth.shape
    normal = np.array([a, b, 1.0])
    u3 = np.array([1.0, 0.0, -a]) / np.linalg.norm([1.0, 0.0, -a])
    v3 = np.cross(normal, u3)
    v3 /= np.linalg.norm(v3)
    out = np.zeros((18, height, width))
    for i in range(height):
        for j in range(width):
            window = depth[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2]  # the in-map part
            z_center = depth[i, j]
            center = np.array(
                [
                    (j - camera.cx) * z_center / camera.fx,
                    (i - camera.cy) * z_center / camera.fy,
                    z_center,
                ]
            )
            step = max(z_center, window.mean())
            for k, (r, c) in enumerate((r, c) for r in (-1, 0, 1) for c in (-1, 0, 1)):
                point = center + c * step / camera.fx * u3 + r * step / camera.fy * v3
                u = camera.fx * point[0] / point[2] + camera.cx
                v = camera.fy * point[1] / point[2] + camera.cy
                out[2 * k, i, j] = v - (i + r)
                out[2 * k + 1, i, j] = u - (j + c)
    return out


def test_constant_fronto_parallel_depth_gives_exactly_zero():
    for depth_m in (0.37, 1.0, 2.5, 7.123):
        offsets = zacn_offsets(torch.full((2, 1, 5, 16), depth_m), MAP)
        assert offsets.shape == (2, 18, 5, 16)
        assert torch.count_nonzero(offsets) == 0


def test_tilted_plane_gives_the_analytic_offsets():
    a, b, d = 0.35, -0.6, -2.0
    depth = plane_depth(a, b, d, MAP)
    assert depth.min() > 0
    ours = zacn_offsets(torch.from_numpy(depth).float().view(1, 1, 5, 16), MAP)[0].double().numpy()
    expected = expected_offsets(depth, a, b, MAP)
    assert np.abs(expected).max() > 0.05  # the tilt really moves the kernel
    assert np.abs(ours - expected).max() < 2e-3


def test_same_plane_in_float64_matches_tightly():
    a, b, d = -0.2, 0.45, -1.5
    depth = plane_depth(a, b, d, MAP)
    ours = zacn_offsets(torch.from_numpy(depth).view(1, 1, 5, 16), MAP)[0].numpy()
    assert np.abs(ours - expected_offsets(depth, a, b, MAP)).max() < 1e-9


def test_zero_depth_holes_give_zero_offsets_and_no_nan():
    depth = torch.from_numpy(plane_depth(0.35, -0.6, -2.0, MAP)).float().view(1, 1, 5, 16)
    depth[0, 0, 2, 7] = 0.0
    offsets = zacn_offsets(depth, MAP)
    assert torch.isfinite(offsets).all()
    # Every window that contains the hole (rows 1–3, columns 6–8) is degenerate.
    assert torch.count_nonzero(offsets[0, :, 1:4, 6:9]) == 0
    assert torch.count_nonzero(offsets[0, :, :, 10:]) > 0


def test_all_zero_depth_gives_zero_offsets():
    offsets = zacn_offsets(torch.zeros(1, 1, 5, 16), MAP)
    assert torch.isfinite(offsets).all() and torch.count_nonzero(offsets) == 0
