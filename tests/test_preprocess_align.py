"""Depth aligned to color at model resolution (`FrameSpec.depth_align_at = "model"`): the numpy
definition, the graph that computes it bit for bit, its geometry against librealsense's own
rs.align, and what the car checks before it uses a camera's calibration."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from benchmarks.mock_devices import SoftwareCamera
from edge.camera import Intrinsics, depth_to_color, nominal_depth_to_color
from edge.metadata import MetadataError, ModelMetadata
from edge.preprocess import FrameSpec, align_depth, depth_pixel_span, downscale_depth, preprocess
from edge.preprocess_graph import Downscaler
from edge.synthetic_frames import synthetic_frames
from runtime.errors import ModelMismatch
from runtime.frames import SourceInfo
from runtime.realsense import RealSenseSource

ALIGNED = FrameSpec(filter="area", depth_align_at="model")


def turned(degrees_y: float, degrees_x: float) -> np.ndarray:
    """A rotation about y, then x (row-major)."""
    a, b = np.radians(degrees_y), np.radians(degrees_x)
    about_y = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    about_x = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return about_x @ about_y


def d435i_map(spec: FrameSpec, rotation=None, translation=(0.015, 0.0003, -0.0002)) -> np.ndarray:
    h, w = spec.model_height, spec.model_width
    depth, color = Intrinsics.from_fov(848, 480, 87, 58), Intrinsics.from_fov(848, 480, 69, 42)
    rotation = turned(1.0, -0.5) if rotation is None else rotation
    return depth_to_color(depth, color, rotation, translation, spec.depth_units_m, (w, h))


def scene(spec: FrameSpec, seed: int = 0) -> np.ndarray:
    """Depth frames with what alignment must get right: a near box in front of a far wall (an
    occlusion edge), holes, and the synthetic frames' ramps."""
    depth = next(iter(synthetic_frames(spec, 1, seed=seed)))[1].copy()
    depth[120:300, 300:520] = 700
    depth[::9, ::7] = 0
    depth[400:, :100] = 0
    return depth


@pytest.mark.parametrize("filter", ["area", "lanczos"])
def test_the_graph_aligns_as_the_definition_bit_for_bit(filter):
    spec = dataclasses.replace(ALIGNED, filter=filter)
    downscale = Downscaler(spec)
    for seed, calibration in enumerate((d435i_map(spec), d435i_map(spec, turned(-3, 2), (0.05, 0.01, 0.0)))):
        rgb, _ = next(iter(synthetic_frames(spec, 1, seed=seed)))
        depth = scene(spec, seed)
        _, small = downscale(rgb, depth, calibration)
        expected = align_depth(downscale_depth(depth, spec), calibration)
        assert np.array_equal(small, expected)
        assert 0.5 < (expected > 0).mean() < 1.0  # something landed, and some cells saw nothing
        model_input = preprocess(rgb, depth, spec, calibration)
        assert np.array_equal(model_input[3], expected.astype(np.float32) * np.float32(spec.depth_units_m))


def test_the_same_camera_leaves_depth_as_it_is():
    depth = scene(ALIGNED)[:120, :212]
    same = np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)
    assert np.array_equal(align_depth(depth, same), depth)


def test_aligned_depth_is_where_the_color_camera_sees_the_surface():
    """A wall at 2 m and a box at 0.8 m, seen by a depth camera and by a color camera turned
    and 15 mm beside it: each color pixel's depth, traced from the color camera itself,
    against the depth camera's frame aligned by `align_depth` (the depth camera's z kept)."""
    h, w = ALIGNED.model_height, ALIGNED.model_width
    rotation, translation = turned(2.0, -1.0), np.array([0.015, 0.002, 0.001])
    depth_camera = Intrinsics.from_fov(w, h, 87, 58)
    color_camera = Intrinsics.from_fov(w, h, 69, 42)
    box = (-0.2, 0.1, -0.15, 0.05)  # x, y extent at 0.8 m in the depth camera's frame

    def depth_at(points: np.ndarray) -> np.ndarray:  # the depth camera's z of its rays [.., 3]
        near = points * (0.8 / points[..., 2:])
        inside = (
            (near[..., 0] > box[0])
            & (near[..., 0] < box[1])
            & (near[..., 1] > box[2])
            & (near[..., 1] < box[3])
        )
        return np.where(inside, 0.8, 2.0)

    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack(
        [(u - depth_camera.cx) / depth_camera.fx, (v - depth_camera.cy) / depth_camera.fy, np.ones_like(u)],
        -1,
    )
    seen = np.rint(depth_at(rays) / ALIGNED.depth_units_m).astype(np.uint16)
    # What the color camera sees: its rays, taken into the depth camera's frame, hit the box or the wall.
    color_rays = np.stack(
        [(u - color_camera.cx) / color_camera.fx, (v - color_camera.cy) / color_camera.fy, np.ones_like(u)],
        -1,
    )
    origin = -rotation.T @ translation  # the color camera's centre in the depth camera's frame
    directions = color_rays @ rotation  # Rᵀ · ray, row by row
    truth = np.full((h, w), np.inf)
    for plane_z in (0.8, 2.0):
        t = (plane_z - origin[2]) / directions[..., 2]
        hit = origin + t[..., None] * directions
        on = depth_at(hit) == plane_z
        truth = np.where(on, np.minimum(truth, plane_z), truth)  # the depth camera's z, as rs.align
    calibration = depth_to_color(depth_camera, color_camera, rotation, translation, ALIGNED.depth_units_m)
    aligned = align_depth(seen, calibration).astype(np.float64) * ALIGNED.depth_units_m
    # Two cells either side of the box's outline are left out: a pixel lands on the cell nearest
    # its centre, and a depth pixel is 1.4 cells wide, so an outline moves by up to 1.2 cells.
    edges = np.zeros((h, w), bool)
    boxy = np.isclose(truth, truth.min(), rtol=0.05)
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            edges |= boxy != np.roll(np.roll(boxy, dy, 0), dx, 1)
    close = np.abs(aligned - truth) <= 0.01 * truth
    assert close[~edges].mean() > 0.999
    assert boxy.sum() > 500 and close[boxy & ~edges].all()  # the box is where the color camera sees it


def test_alignment_agrees_with_librealsense():
    """rs.align at the camera's resolution, then downscaled, against the unaligned frame
    downscaled, then aligned here, from the calibration the source reports (a color camera
    turned by 2° and 15 mm beside depth: librealsense's column-major rotation read right)."""
    spec = FrameSpec(raw_width=424, raw_height=240, downscale=2, filter="area", depth_align_at="model")
    camera = SoftwareCamera(spec, rotation=turned(2.0, 1.0))
    depth = np.full((240, 424), 1500, np.uint16)
    depth[60:150, 120:260] = 800
    camera.frames = [(rgb, depth) for rgb, _ in camera.frames]
    framesets = {}
    for aligned in (True, False):
        with RealSenseSource(424, 240, 30, align_depth_to_color=aligned, device=camera.device) as source:
            halt = camera.stream()
            try:
                framesets[aligned] = source.read(timeout_s=1.0)
            finally:
                halt.set()
            info = source.info
    h, w = spec.model_height, spec.model_width
    rotation, translation = info.depth_to_color_m
    calibration = depth_to_color(
        info.depth_intrinsics.scaled(w, h),
        info.intrinsics.scaled(w, h),
        rotation,
        translation,
        spec.depth_units_m,
    )
    ours = align_depth(downscale_depth(framesets[False].depth, spec), calibration).astype(float)
    theirs = downscale_depth(framesets[True].depth, spec).astype(float)
    both = (ours > 0) & (theirs > 0)
    assert both.mean() > 0.9
    assert (np.abs(ours - theirs)[both] <= 0.01 * theirs[both]).mean() > 0.97


def test_a_depth_camera_too_coarse_for_the_neighbourhood_is_measured():
    h, w = ALIGNED.model_height, ALIGNED.model_width
    assert depth_pixel_span(nominal_depth_to_color(w, h, 0.001), h, w) == pytest.approx(1.44, abs=0.02)
    coarse = depth_to_color(
        Intrinsics.from_fov(w, h, 120, 100),
        Intrinsics.from_fov(w, h, 50, 30),
        np.eye(3),
        [0.015, 0, 0],
        0.001,
    )
    assert depth_pixel_span(coarse, h, w) > 2


def test_the_spec_and_the_map_are_checked():
    with pytest.raises(ValueError, match="depth_align_at"):
        FrameSpec(depth_align_at="somewhere")
    with pytest.raises(ValueError, match="needs depth_aligned_to_color"):
        FrameSpec(depth_align_at="model", depth_aligned_to_color=False)
    with pytest.raises(ValueError, match=r"\[3, 4\]"):
        align_depth(np.zeros((4, 4), np.uint16), np.eye(3))
    with pytest.raises(ValueError, match="orthonormal"):
        depth_to_color(
            Intrinsics.from_fov(10, 10, 60, 60),
            Intrinsics.from_fov(10, 10, 60, 60),
            np.ones((3, 3)),
            [0, 0, 0],
            1e-3,
        )
    rgb, depth = next(iter(synthetic_frames(ALIGNED, 1, seed=0)))
    with pytest.raises(ValueError, match="pass the camera's map"):
        Downscaler(ALIGNED)(rgb, depth)
    with pytest.raises(ValueError, match="pass the camera's map"):
        preprocess(rgb, depth, ALIGNED)


def test_a_dataset_of_unaligned_recordings_is_aligned_with_each_ones_calibration(tmp_path):
    from edge.data.build import DatasetError, build_dataset
    from edge.data.formats.episode import episode_recording
    from tests.support import record_episode

    small = FrameSpec(raw_width=424, raw_height=240, downscale=2, filter="area")
    unaligned = source_info(width=424, height=240, intrinsics=Intrinsics.from_fov(424, 240, 69, 42))
    episode, pairs = record_episode(tmp_path / "unaligned", 20, seed=3, spec=small, info=unaligned)
    build_dataset([episode_recording(episode)], tmp_path / "dataset", 2, "area", "model")
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    spec = FrameSpec.from_dict(manifest["recordings"][0]["frame_spec"])
    assert spec == dataclasses.replace(small, depth_align_at="model")
    h, w = spec.model_height, spec.model_width
    depth, color = Intrinsics.from_fov(848, 480, 87, 58), Intrinsics.from_fov(424, 240, 69, 42)
    calibration = depth_to_color(depth.scaled(w, h), color.scaled(w, h), np.eye(3), (0.015, 0.0, 0.0), 0.001)
    with np.load(tmp_path / "dataset" / manifest["shards"][0]["file"]) as shard:
        expected = align_depth(downscale_depth(pairs[5][1], small), calibration)
        assert np.array_equal(shard["depth"][5], expected)
    aligned, _ = record_episode(tmp_path / "aligned", 5, seed=4, spec=small)
    with pytest.raises(DatasetError, match="aligned to color already"):
        build_dataset([episode_recording(aligned)], tmp_path / "other", 2, "area", "model")


@pytest.fixture(scope="module")
def aligning_model(tmp_path_factory):
    from export.onnx_export import export_untrained

    return export_untrained("early-lstm", tmp_path_factory.mktemp("align"), 2, ALIGNED)


def test_an_aligning_model_declares_the_map_and_a_file_without_it_is_refused(aligning_model):
    from edge.metadata import read_metadata

    metadata = read_metadata(aligning_model)
    assert metadata.frame.aligns_in_graph and "depth_to_color" in {spec.name for spec in metadata.inputs}
    data = json.loads(metadata.to_json())
    data["inputs"] = [item for item in data["inputs"] if item["name"] != "depth_to_color"]
    with pytest.raises(MetadataError, match="no depth_to_color input"):
        ModelMetadata.from_json(json.dumps(data))


def source_info(**changes) -> SourceInfo:
    frame = ALIGNED
    info = SourceInfo(
        name="camera", width=frame.raw_width, height=frame.raw_height, fps=30, has_depth=True,
        depth_aligned_to_color=False, depth_units_m=frame.depth_units_m,
        intrinsics=Intrinsics.from_fov(848, 480, 69, 42),
        depth_intrinsics=Intrinsics.from_fov(848, 480, 87, 58),
        depth_to_color_m=(tuple(np.eye(3).ravel()), (0.015, 0.0, 0.0)),
    )  # fmt: skip
    return dataclasses.replace(info, **changes)


def test_the_car_feeds_the_cameras_own_map_and_refuses_what_it_cannot_align(aligning_model):
    from runtime.inference import OnnxPolicy
    from runtime.synthetic_camera import SyntheticCamera

    policy = OnnxPolicy(aligning_model)
    policy.check_source(source_info())
    h, w = ALIGNED.model_height, ALIGNED.model_width
    depth, color = Intrinsics.from_fov(848, 480, 87, 58), Intrinsics.from_fov(848, 480, 69, 42)
    expected = depth_to_color(depth.scaled(w, h), color.scaled(w, h), np.eye(3), (0.015, 0.0, 0.0), 0.001)
    assert np.array_equal(policy._feeds["depth_to_color"], expected)
    for changes, reason in (
        ({"depth_aligned_to_color": True}, "already aligned"),
        ({"depth_intrinsics": None}, "calibration"),
        ({"depth_to_color_m": None}, "calibration"),
        ({"depth_to_color_m": ((1.0,) * 9, (0.0, 0.0, 0.0))}, "orthonormal"),
        ({"depth_intrinsics": Intrinsics.from_fov(848, 480, 150, 130)}, "spans"),
    ):
        with pytest.raises(ModelMismatch, match=reason):
            policy.check_source(source_info(**changes))
    with SyntheticCamera(ALIGNED, paced=False) as camera:  # a dry run: the nominal D435i's map
        policy.check_source(camera.info)
        steering = [policy.step(camera.read(1.0)) for _ in range(3)]
    assert all(np.isfinite(steering))
