"""Preprocessing: the integer Lanczos and area definitions (numpy), the ONNX graph that
computes them bit for bit, their agreement with Pillow, and depth handling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from PIL import Image

from edge.preprocess import (
    ADJACENT_TAP_LIMIT,
    DATASET_FILTER,
    FLOAT_EXACT,
    INTERLEAVED_TAP_LIMIT,
    FrameSpec,
    depth_bytes,
    downscale_depth,
    downscale_rgb,
    frame_feeds,
    integer_filters,
    lanczos_weights,
    preprocess,
)
from edge.preprocess_graph import Downscaler
from edge.synthetic_frames import synthetic_frames
from tests.support import hard_edges_image, pillow_lanczos

SPECS = [  # Lanczos (AREA: the same with the area filter, new data's default)
    FrameSpec(filter="lanczos"),
    FrameSpec(raw_width=424, raw_height=240, downscale=2, filter="lanczos"),
    FrameSpec(raw_width=636, raw_height=480, downscale=3, filter="lanczos"),
    FrameSpec(raw_width=212, raw_height=120, downscale=1, filter="lanczos"),
]
SPEC_IDS = ["848x480-by-4", "424x240-by-2", "636x480-by-3", "212x120-by-1"]
AREA = [dataclasses.replace(spec, filter="area") for spec in SPECS]


def crop(image: np.ndarray, spec: FrameSpec) -> np.ndarray:
    return np.ascontiguousarray(image[: spec.raw_height, : spec.raw_width])


def hard_depth(spec: FrameSpec, seed: int = 0) -> np.ndarray:
    """Every byte pattern that matters: holes, 0 next to far, exact multiples of 256 (low
    byte 0), the largest value, and values below 256 (high byte 0)."""
    rng = np.random.default_rng(seed)
    depth = rng.integers(200, 9000, (spec.raw_height, spec.raw_width)).astype(np.uint16)
    depth[::7, ::5] = 0
    depth[10:60, 20:90] = 0
    depth[:, -30:] = 65535
    depth[-40:, :50] = 256 * rng.integers(1, 40, (40, 50))
    depth[-40:, 60:120] = rng.integers(1, 256, (40, 60))
    return depth


@pytest.mark.parametrize("spec", SPECS + AREA, ids=SPEC_IDS + [f"area-{name}" for name in SPEC_IDS])
def test_the_graph_computes_the_definition_bit_for_bit(spec):
    downscale = Downscaler(spec)
    frames = [(crop(rgb, spec), depth) for rgb, depth in synthetic_frames(spec, 2, seed=5)]
    frames.append((crop(hard_edges_image(), spec), hard_depth(spec)))
    for rgb, depth in frames:
        rgb_small, depth_small = downscale(rgb, depth)
        assert rgb_small.shape == (spec.model_height, spec.model_width, 3)
        assert np.array_equal(rgb_small, downscale_rgb(rgb, spec))
        assert np.array_equal(depth_small, downscale_depth(depth, spec))


@pytest.mark.parametrize("spec", SPECS[:3], ids=SPEC_IDS[:3])
def test_rgb_matches_pillow_lanczos_within_one_level(spec):
    """A reported figure, not the contract (training and the car agree exactly): never more
    than 2 levels off; within one level for ≥ 99.9 % of a scene's values and ≥ 98 % on
    saturated edges, where the int8 taps differ most (2× downscale: the coarsest taps)."""
    for image, share in ((next(synthetic_frames(FrameSpec(), 1))[0], 0.999), (hard_edges_image(), 0.98)):
        ours = downscale_rgb(crop(image, spec), spec).astype(int)
        difference = np.abs(ours - pillow_lanczos(crop(image, spec), spec.downscale).astype(int))
        assert (difference <= 1).mean() >= share
        assert difference.max() <= 2


@pytest.mark.parametrize("spec", SPECS[:3], ids=SPEC_IDS[:3])
def test_integer_taps_sum_to_their_scale_and_keep_every_sum_exact(spec):
    taps = integer_filters(spec)
    for matrix, scale in (
        (taps.width, taps.width_scale),
        (taps.height, taps.height_scale),
        (taps.depth_width, taps.depth_scale),
        (taps.depth_height, taps.depth_scale),
    ):
        assert np.all(matrix.sum(axis=1) == scale)
        assert np.abs(matrix).max() <= INTERLEAVED_TAP_LIMIT
    assert np.abs(taps.height).max() <= ADJACENT_TAP_LIMIT  # two uint8·int8 products fit an int16
    reach = np.abs(taps.depth_width).sum(1).max() * np.abs(taps.depth_height).sum(1).max()
    assert 255 * reach <= FLOAT_EXACT  # the float vertical pass adds integers below 2²⁴
    weights = lanczos_weights(spec.raw_width, spec.model_width)
    assert np.abs(taps.width / taps.width_scale - weights).max() < 1 / taps.width_scale


def test_weights_rows_sum_to_one_and_are_local():
    weights = lanczos_weights(848, 212)
    assert np.allclose(weights.sum(axis=1), 1.0)
    assert np.count_nonzero(weights[100]) <= 24  # 3 lobes × 4 input pixels on each side


def test_constant_depth_stays_constant_and_holes_stay_out_of_the_average():
    depth = np.full((480, 848), 1234, np.uint16)
    depth[::7, ::5] = 0  # scattered missing pixels must not pull the depth towards 0
    out = downscale_depth(depth, FrameSpec())
    assert out.dtype == np.uint16 and out.shape == (120, 212)
    assert np.all(out == 1234)


def test_large_holes_become_no_data_and_edges_do_not_blend_with_zero():
    depth = np.full((480, 848), 2000, np.uint16)
    depth[100:300, 200:500] = 0
    out = downscale_depth(depth, FrameSpec())
    assert np.all(out[30:70, 55:120] == 0)  # inside the hole
    valid = out[out > 0]
    assert valid.min() >= 1990 and valid.max() <= 2010  # nothing blended towards 0


def test_depth_goes_to_the_graph_twice_without_a_copy():
    rgb, depth = next(synthetic_frames(FrameSpec(), 1))
    feeds = frame_feeds(rgb, depth)
    assert np.shares_memory(feeds["depth"], depth) and np.shares_memory(feeds["depth_bytes"], depth)
    assert feeds["depth_bytes"].shape == (1, 480, 1696)
    assert np.array_equal(
        depth_bytes(depth)[:, 1::2].astype(np.uint16) * 256 + depth_bytes(depth)[:, ::2], depth
    )
    assert set(frame_feeds(rgb, depth, inputs={"rgb", "depth"})) == {"rgb", "depth"}


def test_an_rgb_d_downscaler_needs_the_depth_frame():
    rgb, _ = next(synthetic_frames(FrameSpec(), 1))
    with pytest.raises(ValueError, match="depth: this downscaler was built for RGB-D"):
        Downscaler(FrameSpec())(rgb)
    rgb_small, depth_small = Downscaler(FrameSpec(), with_depth=False)(rgb)
    assert depth_small is None and np.array_equal(rgb_small, downscale_rgb(rgb, FrameSpec()))


def test_model_input_scales_rgb_and_depth():
    spec = FrameSpec()
    rgb = np.full((480, 848, 3), 255, np.uint8)
    depth = np.full((480, 848), 1500, np.uint16)
    frame = preprocess(rgb, depth, spec)
    assert frame.shape == (4, 120, 212) and frame.dtype == np.float32
    assert np.allclose(frame[:3], 1.0) and np.allclose(frame[3], 1.5)
    assert preprocess(rgb, None, spec).shape == (3, 120, 212)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="rgb: expected a uint8 array"):
        downscale_rgb(np.zeros((480, 848, 3), np.float32), FrameSpec())
    with pytest.raises(ValueError, match="not divisible by 7"):
        FrameSpec(downscale=7)


@pytest.mark.parametrize("factor", [2, 4])
def test_area_rgb_is_pillows_reduce_bit_for_bit(factor):
    spec = FrameSpec(raw_width=424, raw_height=240, downscale=factor, filter="area")
    for image in (crop(next(synthetic_frames(FrameSpec(), 1))[0], spec), crop(hard_edges_image(), spec)):
        expected = np.asarray(Image.fromarray(image).reduce(factor))
        assert np.array_equal(downscale_rgb(image, spec), expected)
        assert np.array_equal(Downscaler(spec, with_depth=False)(image)[0], expected)


def test_area_rgb_rounds_the_block_mean_half_up():
    spec = FrameSpec(raw_width=4, raw_height=2, downscale=2, filter="area")
    rgb = np.zeros((2, 4, 3), np.uint8)
    rgb[0, 0] = [1, 2, 3]  # block sums 1, 2, 3 of 4 pixels: means 0.25, 0.5, 0.75
    rgb[:, 2:] = 200
    assert downscale_rgb(rgb, spec).tolist() == [[[0, 1, 1], [200, 200, 200]]]


@pytest.mark.parametrize("factor", [2, 3, 4, 8])
def test_the_area_graph_rounds_every_block_sum_as_the_definition(factor):
    """Every sum a block can have (0 … 255·n), ties included: the graph's rounding is not
    the definition's arithmetic, so it is held to it on all of them."""
    n, columns = factor**2, 64
    sums = np.arange(255 * n + 1)
    sums = np.pad(sums, (0, -len(sums) % columns)).reshape(-1, columns)  # one block per sum
    rows = sums.shape[0]
    rank = np.arange(n).reshape(factor, factor)  # pixel k of a block holds sum // n + (k < sum % n)
    blocks = sums[:, None, :, None] // n + (rank[None, :, None, :] < sums[:, None, :, None] % n)
    image = np.repeat(blocks.reshape(rows * factor, columns * factor)[..., None], 3, axis=2).astype(np.uint8)
    spec = FrameSpec(raw_width=columns * factor, raw_height=rows * factor, downscale=factor, filter="area")
    expected = downscale_rgb(image, spec)
    assert np.array_equal(expected[..., 0], (2 * sums + n) // (2 * n))
    assert np.array_equal(Downscaler(spec, with_depth=False)(image)[0], expected)


def test_area_depth_averages_valid_pixels_and_needs_half_of_the_block():
    spec = FrameSpec(raw_width=16, raw_height=4, downscale=4, filter="area")
    depth = np.full((4, 16), 1000, np.uint16)
    depth[0, 0] = 0  # 15 valid of 16: the mean of the valid ones
    depth[:2, 4:8] = 0  # 8 valid: still a depth
    depth[:2, 8:12], depth[2, 8] = 0, 0  # 7 valid: no data
    depth[:, 12:], depth[0, 12] = 3000, 3001  # the mean 3000.0625 rounds to 3000
    for out in (downscale_depth(depth, spec), Downscaler(spec)(np.zeros((4, 16, 3), np.uint8), depth)[1]):
        assert out.tolist() == [[1000, 1000, 0, 3000]]


def test_area_depth_edges_do_not_ring_where_lanczos_overshoots():
    """A step from 0.5 m to 5 m: Lanczos's negative lobes put depths outside the step's two
    sides next to it (surfaces that are not there); block means never leave [0.5, 5] m."""
    depth = np.full((480, 848), 500, np.uint16)
    depth[:, 423:] = 5000
    lanczos = downscale_depth(depth, FrameSpec(filter="lanczos"))
    area = downscale_depth(depth, FrameSpec(filter="area"))
    assert lanczos.min() < 500 or lanczos.max() > 5000
    assert area.min() == 500 and area.max() == 5000


def test_a_bad_filter_is_named():
    with pytest.raises(ValueError, match="filter: must be one of lanczos, area, got 'box'"):
        FrameSpec(filter="box")
    with pytest.raises(ValueError, match="filter: area is exact up to downscale 8"):
        FrameSpec(raw_width=160, raw_height=160, downscale=16, filter="area")
    before_filters = {k: v for k, v in FrameSpec().to_dict().items() if k != "filter"}
    assert FrameSpec().filter == DATASET_FILTER == "area"  # the one default: new data's
    assert FrameSpec.from_dict(before_filters) == FrameSpec(filter="lanczos")  # files from before
