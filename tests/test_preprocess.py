"""The torch-free preprocessing reference: Pillow agreement and depth handling."""

from __future__ import annotations

import numpy as np
import pytest

from edge.preprocess import FrameSpec, downscale_depth, downscale_rgb, lanczos_weights, preprocess
from edge.synthetic_frames import synthetic_frames
from tests.support import hard_edges_image, pillow_lanczos


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_rgb_matches_pillow_lanczos_within_one_level(factor):
    for image in (hard_edges_image(), next(synthetic_frames(FrameSpec(), 1))[0]):
        image = np.ascontiguousarray(image[: 480 // factor * factor, : 848 // factor * factor])
        ours = downscale_rgb(image, factor).astype(int)
        difference = np.abs(ours - pillow_lanczos(image, factor).astype(int))
        assert ours.shape == (480 // factor, 848 // factor, 3)
        assert (difference <= 1).mean() >= 0.999


def test_weights_rows_sum_to_one_and_are_local():
    weights = lanczos_weights(848, 212)
    assert np.allclose(weights.sum(axis=1), 1.0)
    assert np.count_nonzero(weights[100]) <= 24  # 3 lobes × 4 input pixels on each side


def test_constant_depth_stays_constant_and_holes_stay_out_of_the_average():
    depth = np.full((480, 848), 1234, np.uint16)
    depth[::7, ::5] = 0  # scattered missing pixels must not pull the depth towards 0
    out = downscale_depth(depth, 4)
    assert out.dtype == np.uint16 and out.shape == (120, 212)
    assert np.all(out == 1234)


def test_large_holes_become_no_data_and_edges_do_not_blend_with_zero():
    depth = np.full((480, 848), 2000, np.uint16)
    depth[100:300, 200:500] = 0
    out = downscale_depth(depth, 4)
    assert np.all(out[30:70, 55:120] == 0)  # inside the hole
    valid = out[out > 0]
    assert valid.min() >= 1990 and valid.max() <= 2010  # nothing blended towards 0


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
        downscale_rgb(np.zeros((480, 848, 3), np.float32), 4)
    with pytest.raises(ValueError, match="not divisible by 7"):
        FrameSpec(downscale=7)
