"""ZACN: deformable-convolution offsets from depth geometry (Wu et al., ACCV 2020).

For every 3×3 window of a metric depth map the 9 pixels are back-projected, a plane is fitted
to them, the kernel is laid flat on that plane with a step that keeps its footprint one pixel at
the centre's depth, and the projected kernel points minus the regular grid are the offsets.
Everything is vectorized over the batch and the map; nothing here is learned.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from edge.camera import Intrinsics

# Windows whose fit is this ill-conditioned (relative determinant) count as degenerate.
_DEGENERATE_DETERMINANT = 1e-6


def zacn_offsets(depth_m: torch.Tensor, intrinsics: Intrinsics) -> torch.Tensor:
    """depth_m [B, 1, h, w] in metres (0 = no data), intrinsics of that h × w map.

    Returns offsets [B, 18, h, w]: (dy, dx) per kernel point, row-major, as DeformConv wants.
    Constant fronto-parallel depth gives exactly zero; a window with a hole (zero depth inside
    the map), or whose fit is degenerate, gives zero offsets.
    """
    batch, _, height, width = depth_m.shape
    dtype, device = depth_m.dtype, depth_m.device
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy

    def windows(t: torch.Tensor) -> torch.Tensor:  # [N, 1, h, w] → [N, 9, h, w]
        return F.unfold(F.pad(t, (1, 1, 1, 1)), kernel_size=3).view(t.shape[0], 9, height, width)

    depth = windows(depth_m)
    inside = windows(torch.ones(1, 1, height, width, dtype=dtype, device=device))
    kernel_r = torch.tensor([-1, -1, -1, 0, 0, 0, 1, 1, 1], dtype=dtype, device=device).view(1, 9, 1, 1)
    kernel_c = torch.tensor([-1, 0, 1, -1, 0, 1, -1, 0, 1], dtype=dtype, device=device).view(1, 9, 1, 1)
    v_center = torch.arange(height, dtype=dtype, device=device).view(1, 1, -1, 1)
    u_center = torch.arange(width, dtype=dtype, device=device).view(1, 1, 1, -1)

    z_center = depth[:, 4:5]
    valid = (z_center > 0) & ((depth > 0) | (inside == 0)).all(dim=1, keepdim=True)
    z_safe = torch.where(valid, z_center, torch.ones_like(z_center))

    # Back-projection of the window, then a least-squares plane Z = −aX − bY − d through it.
    x = (u_center + kernel_c - cx) * depth / fx
    y = (v_center + kernel_r - cy) * depth / fy
    count = inside.sum(dim=1, keepdim=True)
    x_dev = (x - (inside * x).sum(dim=1, keepdim=True) / count) * inside
    y_dev = (y - (inside * y).sum(dim=1, keepdim=True) / count) * inside
    # Deviations from the centre depth, not the mean: constant depth then gives exact zeros
    # (the slope is the same, since the x and y deviations sum to zero).
    z_dev = (depth - z_center) * inside
    sxx, syy, sxy = (
        (x_dev * x_dev).sum(1, True),
        (y_dev * y_dev).sum(1, True),
        (x_dev * y_dev).sum(1, True),
    )
    sxz, syz = (x_dev * z_dev).sum(1, True), (y_dev * z_dev).sum(1, True)
    determinant = sxx * syy - sxy * sxy
    well_posed = determinant > _DEGENERATE_DETERMINANT * sxx * syy
    valid = valid & well_posed
    determinant = torch.where(valid, determinant, torch.ones_like(determinant))
    a = torch.where(valid, -(syy * sxz - sxy * syz) / determinant, torch.zeros_like(determinant))
    b = torch.where(valid, -(sxx * syz - sxy * sxz) / determinant, torch.zeros_like(determinant))

    # In-plane axes: u3 = normalize(1, 0, −a); v3 = normalize(n × u3) with n = (a, b, 1).
    u_norm = torch.sqrt(1 + a * a)
    u3x, u3z = 1 / u_norm, -a / u_norm
    v3x, v3y, v3z = b * u3z, u3x - a * u3z, -b * u3x
    v_norm = torch.sqrt(v3x * v3x + v3y * v3y + v3z * v3z)
    v3x, v3y, v3z = v3x / v_norm, v3y / v_norm, v3z / v_norm

    # Step per axis s = max(Z_centre, Z_mean) / f, written as k·Z_centre/f with k ≥ 1.
    ratio_mean = (inside * depth / z_safe).sum(dim=1, keepdim=True) / count
    k = torch.clamp(ratio_mean, min=1.0)

    # Kernel point (r, c) = P_centre + D with D/Z_centre = c·k/fx·u3 + r·k/fy·v3; its projection
    # relative to the centre pixel, in a form where fx and fy cancel exactly.
    dz = kernel_c * k * u3z / fx + kernel_r * k * v3z / fy
    du = (kernel_c * k * u3x + kernel_r * k * v3x * (fx / fy) - (u_center - cx) * dz) / (1 + dz)
    dv = (kernel_r * k * v3y - (v_center - cy) * dz) / (1 + dz)
    # A kernel point that would land near or behind the camera marks the window degenerate.
    valid = valid & (1 + dz > 0.1).all(dim=1, keepdim=True)
    offset_y = torch.where(valid, dv - kernel_r, torch.zeros_like(dv))
    offset_x = torch.where(valid, du - kernel_c, torch.zeros_like(du))
    return torch.stack((offset_y, offset_x), dim=2).view(batch, 18, height, width)
