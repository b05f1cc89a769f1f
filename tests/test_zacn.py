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


def authors_reference(depth: np.ndarray) -> np.ndarray:
    """The authors' computeOffset step by step, window by window, in their own order: the 3×3
    normal equations of a·x + b·y + d = −z, the axes of their orthoProjVect, their grid (its
    slow index along u₃), the projection, then their reordering to DeformConv's row-major
    (dy, dx) pairs, minus the regular grid."""
    f, c0 = 575.8157348632812, 250.0
    height, width = depth.shape
    out = np.zeros((18, height, width))
    centres = depth[1:-1, 1:-1]
    z_mean = centres.mean()
    for i in range(1, height - 1):
        for j in range(1, width - 1):
            rows, cols = np.mgrid[i - 1 : i + 2, j - 1 : j + 2]
            z = depth[i - 1 : i + 2, j - 1 : j + 2].ravel()
            x, y = (cols.ravel() - c0) / f * z, (rows.ravel() - c0) / f * z
            a_matrix = np.stack([x, y, np.ones(9)], axis=1)
            a, b, _ = np.linalg.solve(a_matrix.T @ a_matrix, a_matrix.T @ -z)
            normal = np.array([a, b, 1.0])
            u3 = np.array([0.0, 0.0, 1.0]) - normal / (normal @ normal)
            u3 /= np.linalg.norm(u3)
            v3 = np.cross(normal, u3)
            v3 /= np.linalg.norm(v3)
            z_centre = depth[i, j]
            centre = np.array([(j - c0) / f * z_centre, (i - c0) / f * z_centre, z_centre])
            step = z_mean * max(z_centre / z_mean, 1.0) / f
            theirs = []  # their grid order: the slow index steps along u₃, the fast along v₃
            for slow in (-1, 0, 1):
                for fast in (-1, 0, 1):
                    point = centre + slow * step * u3 + fast * step * v3
                    theirs.append((point[1] * f / point[2] + c0, point[0] * f / point[2] + c0))  # (v, u)
            for k in range(9):  # their inv_adapted[..., i·3 + j] = adapted[..., j·3 + i]
                r, c = divmod(k, 3)
                v, u = theirs[c * 3 + r]
                out[2 * k, i, j] = v - (i + r - 1)
                out[2 * k + 1, i, j] = u - (j + c - 1)
    return out


def test_the_authors_offsets_follow_their_code():
    from edge.models.zacn import zacn_offsets_authors

    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:5, 0:16].astype(np.float64)
    depth = 1.5 + 0.08 * u - 0.11 * v + 0.02 * rng.standard_normal((5, 16))  # a noisy tilted plane
    ours = zacn_offsets_authors(torch.from_numpy(depth).view(1, 1, 5, 16))[0].numpy()
    expected = authors_reference(depth)
    np.testing.assert_allclose(ours, expected, atol=1e-8)
    assert np.abs(expected).max() > 0.05  # not trivially zero
    assert (ours[:, 0] == 0).all() and (ours[:, :, -1] == 0).all()  # the border: padding


def test_the_authors_offsets_match_their_codes_own_numbers_in_float32():
    """tests/data/zacn_authors_reference.npz: Wu et al.'s `computeOffset` (Zongwei97/
    Depth-Adapted-CNN, aCNN.py at 543bd61, run on the CPU with `.cuda()` as the identity) on a
    12×24 depth map like the padded head's (a floor nearing downwards, a wall, 3 cm noise), in
    metres and z-scored as their normalization hands it over; their offsets for the interior
    windows. float32 input, as the model runs."""
    from pathlib import Path

    from edge.models.zacn import zacn_offsets_authors

    reference = np.load(Path(__file__).parent / "data" / "zacn_authors_reference.npz")
    for depth, theirs in (("depth", "offsets"), ("depth_zscore", "offsets_zscore")):
        frame = torch.from_numpy(reference[depth])[None, None]
        ours = zacn_offsets_authors(frame)
        assert ours.dtype == torch.float32
        assert np.abs(ours.numpy()[:, :, 1:-1, 1:-1] - reference[theirs]).max() <= 1e-3


def test_the_authors_offsets_are_zero_where_their_arithmetic_has_no_value():
    """Constant depth makes their u₃ = ẑ − n/|n|² the zero vector (their code: NaN); depth 0
    puts a kernel point at the camera (their code: ∞). Both give zero offsets here."""
    from edge.models.zacn import zacn_offsets_authors

    flat = zacn_offsets_authors(torch.full((1, 1, 5, 16), 2.0, dtype=torch.float64))
    assert torch.isfinite(flat).all() and (flat == 0).all()
    depth = torch.linspace(1.0, 2.0, 80, dtype=torch.float64).view(1, 1, 5, 16).clone()
    depth[0, 0, 2, 5] = 0.0
    offsets = zacn_offsets_authors(depth)
    assert torch.isfinite(offsets).all()
    assert (offsets[0, :, 2, 5] == 0).all() and (offsets[0, :, 2, 8] != 0).any()


def test_aligned_sampling_reads_the_depth_the_feature_map_sees_centred():
    """Unpadded, cell (i, j) of the 5×16 map is centred on input pixel (42 + 8i, 42 + 8j): the
    aligned offsets take the mean depth of the 8×8 box there, so depth outside rows 38–77
    and columns 38–165 does not move them, where the whole-frame squeeze does."""
    from edge.camera import D435I_NOMINAL
    from edge.models.config import ModelConfig
    from edge.models.extractors import DepthAdapted

    def extractor(mode):
        return DepthAdapted(ModelConfig("zacn-lstm", intrinsics=D435I_NOMINAL, zacn_offsets=mode))

    aligned, paper = extractor("aligned"), extractor("paper")
    assert aligned.box == (38, 38, 8)
    v, u = torch.meshgrid(torch.arange(120.0), torch.arange(212.0), indexing="ij")
    frames = torch.zeros(1, 4, 120, 212)
    frames[0, 3] = 1.0 + 0.004 * u + 0.01 * v  # a tilted floor-like plane, metres
    changed = frames.clone()
    changed[0, 3, 90:] += 0.5  # the bottom of the frame, outside every centred box
    changed[0, 3, :, :20] -= 0.3  # and the left edge
    offsets = {mode: (m.offsets(frames, frames), m.offsets(changed, changed)) for mode, m in
               (("aligned", aligned), ("paper", paper))}  # fmt: skip
    assert torch.equal(*offsets["aligned"]) and not torch.allclose(*offsets["paper"])
    box = frames[0, 3, 38 + 8 : 46 + 8, 38 + 16 : 46 + 16]  # cell (1, 2)
    assert torch.isclose(aligned._aligned_depth(frames[:, 3:])[0, 0, 1, 2], box.mean())
    assert offsets["aligned"][0].abs().max() > 0.01
