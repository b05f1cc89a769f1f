"""ZACN: deformable-convolution offsets from depth geometry (Wu et al., ACCV 2020).

For every 3×3 window of a metric depth map the 9 pixels are back-projected, a plane is fitted
to them, the kernel is laid flat on that plane with a step that keeps its footprint one pixel at
the centre's depth, and the projected kernel points minus the regular grid are the offsets.
Everything is vectorized over the batch and the map; nothing here is learned.

`zacn_offsets` is that computation as the papers describe it; `zacn_offsets_authors` is the
one in the Depth Matters authors' public code (Wu et al.'s `computeOffset`, which they call on
the depth channel squeezed to the feature map), which differs in five ways (its docstring).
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


# The intrinsics hard-coded in Wu et al.'s `cameraParams`, which the authors kept: one focal
# length and principal point (in pixels) whatever the size of the map.
AUTHORS_FOCAL = 575.8157348632812
AUTHORS_PRINCIPAL = 250.0


def zacn_offsets_authors(depth: torch.Tensor) -> torch.Tensor:
    """depth [B, 1, h, w] as the authors' model hands it over (after its per-image
    normalization, if any; bilinearly squeezed to the map) → offsets [B, 18, h, w].

    Where it differs from `zacn_offsets`, following their code:
    1. the in-plane axis u₃ is the optical axis projected onto the fitted plane,
       normalize(ẑ − n/|n|²) with n = (a, b, 1), and v₃ = normalize(n × u₃) (so the kernel's
       columns follow the depth gradient, whatever its direction);
    2. the step is max(Z_centre, Z̄)/f with Z̄ the mean centre depth over the whole map
       (not over the window);
    3. depth is whatever the model's input holds (normalized, if it normalizes), not metres;
    4. only interior windows get offsets; the border is padded with zeros;
    5. their intrinsics (AUTHORS_FOCAL, AUTHORS_PRINCIPAL), not the camera's.
    Their kernel points are the window centre back-projected plus the steps along u₃, v₃ (not
    projected onto the plane first). As theirs, the geometry runs in float64: the principal
    point (250) lies far outside a 5×16 or 12×24 map, and in float32 the plane fit cancels
    (offsets 1e-2 px from theirs on realistic depth, 1.7 px under z-score; 4e-5 px in float64,
    tests/data/zacn_authors_reference.npz). One change: where their arithmetic has no value (a
    window whose fit or axes are degenerate, e.g. constant depth, or a point at depth 0), their
    code gives NaN or ∞; this gives zero offsets.
    """
    return _zacn_offsets_authors(depth.double()).to(depth.dtype)


def _zacn_offsets_authors(depth: torch.Tensor) -> torch.Tensor:
    batch, _, height, width = depth.shape
    rows, cols = height - 2, width - 2
    dtype, device = depth.dtype, depth.device
    f, c0 = AUTHORS_FOCAL, AUTHORS_PRINCIPAL
    z = F.unfold(depth, kernel_size=3).view(batch, 9, rows, cols)  # interior windows, row-major
    kernel_r = torch.tensor([-1, -1, -1, 0, 0, 0, 1, 1, 1], dtype=dtype, device=device).view(1, 9, 1, 1)
    kernel_c = torch.tensor([-1, 0, 1, -1, 0, 1, -1, 0, 1], dtype=dtype, device=device).view(1, 9, 1, 1)
    v_center = torch.arange(1, height - 1, dtype=dtype, device=device).view(1, 1, -1, 1)
    u_center = torch.arange(1, width - 1, dtype=dtype, device=device).view(1, 1, 1, -1)
    x = (u_center + kernel_c - c0) / f * z
    y = (v_center + kernel_r - c0) / f * z

    # Least squares a·x + b·y + d = −z over the 9 points (their compute_plane), centred form.
    x_dev, y_dev = x - x.mean(1, True), y - y.mean(1, True)
    z_dev = z - z.mean(1, True)
    sxx, syy, sxy = (x_dev * x_dev).sum(1, True), (y_dev * y_dev).sum(1, True), (x_dev * y_dev).sum(1, True)
    sxz, syz = (x_dev * z_dev).sum(1, True), (y_dev * z_dev).sum(1, True)
    determinant = sxx * syy - sxy * sxy
    a = -(syy * sxz - sxy * syz) / determinant
    b = -(sxx * syz - sxy * sxz) / determinant

    # u₃ = normalize(ẑ − n/|n|²), v₃ = normalize(n × u₃), n = (a, b, 1) (their orthoProjVect).
    squared = a * a + b * b + 1
    u3x, u3y, u3z = -a / squared, -b / squared, 1 - 1 / squared
    length = torch.sqrt(u3x * u3x + u3y * u3y + u3z * u3z)
    u3x, u3y, u3z = u3x / length, u3y / length, u3z / length
    v3x, v3y, v3z = b * u3z - u3y, u3x - a * u3z, a * u3y - b * u3x
    length = torch.sqrt(v3x * v3x + v3y * v3y + v3z * v3z)
    v3x, v3y, v3z = v3x / length, v3y / length, v3z / length

    # Step Z̄·max(Z_centre/Z̄, 1)/f along u₃ per kernel column and v₃ per kernel row, from the
    # back-projected centre (their grid3D with bol=True), projected back (their GridProjection).
    z_center = z[:, 4:5]
    z_mean = z_center.mean(dim=(2, 3), keepdim=True)
    step = z_mean * torch.clamp(z_center / z_mean, min=1.0) / f
    px, py = (u_center - c0) / f * z_center, (v_center - c0) / f * z_center
    qx = px + (kernel_c * u3x + kernel_r * v3x) * step
    qy = py + (kernel_c * u3y + kernel_r * v3y) * step
    qz = z_center + (kernel_c * u3z + kernel_r * v3z) * step
    offset_y = qy * f / qz + c0 - (v_center + kernel_r)
    offset_x = qx * f / qz + c0 - (u_center + kernel_c)
    offsets = torch.stack((offset_y, offset_x), dim=2).view(batch, 18, rows, cols)
    offsets = torch.where(
        torch.isfinite(offsets).all(dim=1, keepdim=True), offsets, torch.zeros_like(offsets)
    )
    return F.pad(offsets, (1, 1, 1, 1))
