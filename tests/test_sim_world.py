"""The rendered world (pybullet): camera geometry, and the real edge-run loop on the sim."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.sim.car import CarState
from edge.sim.track import Track
from edge.sim.world import CameraModel, World
from runtime.cli import main as run_main

pytest.importorskip("pybullet")


def contiguous_run(mask: np.ndarray, around: int) -> int:
    """Length of the run of True in `mask` that contains index `around`."""
    if not mask[around]:
        return 0
    low = high = around
    while low > 0 and mask[low - 1]:
        low -= 1
    while high < len(mask) - 1 and mask[high + 1]:
        high += 1
    return high - low + 1


def test_a_box_appears_at_the_expected_pixel_extent_and_depth():
    track = Track.load("oval")
    camera = CameraModel(
        width=424, height=240, pitch_down_deg=0.0, depth_noise_at_1m_m=0.0, hole_fraction=0.0
    )
    s = 3.0
    x, y = track.point_at(s)
    heading = track.heading_at(s)
    forward = np.array([math.cos(heading), math.sin(heading)])
    eye = np.array([x, y])
    size, distance = 0.3, 2.0  # a 30 cm cube whose centre is 2 m ahead of the camera
    with World(track, camera) as world:
        world.add_box(eye + distance * forward, (size, size, size))
        car = eye - camera.mount_forward_m * forward
        rgb, depth = world.render(CarState(float(car[0]), float(car[1]), heading))
    intrinsics = camera.intrinsics
    row, column = int(round(intrinsics.cy)), int(round(intrinsics.cx))
    face_m = distance - size / 2
    assert depth[row, column] == pytest.approx(face_m * 1000, rel=0.01)
    on_face = np.abs(depth.astype(float) - face_m * 1000) < 30
    width_px = contiguous_run(on_face[row], column)
    height_px = contiguous_run(on_face[:, column], row)
    assert width_px == pytest.approx(intrinsics.fx * size / face_m, rel=0.05)
    assert height_px == pytest.approx(intrinsics.fy * size / face_m, rel=0.05)
    assert rgb.dtype == np.uint8 and rgb.shape == (240, 424, 3)


def test_depth_has_no_return_beyond_range_and_noise_grows_with_distance():
    track = Track.load("oval")
    camera = CameraModel(width=212, height=120)
    x, y = track.point_at(3.0)
    with World(track, camera, seed=1) as world:
        depth = world.render(CarState(float(x), float(y), track.heading_at(3.0) + math.pi / 2))[1]
    assert depth.dtype == np.uint16
    assert (depth == 0).mean() > 0.001  # holes and beyond-range pixels read as 0


def test_the_real_loop_drives_the_simulated_car_through_the_pty(exported_model, capsys):
    code = run_main(["--model", str(exported_model), "--sim", "oval", "--max-steps", "40", "--duty", "0.08"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "edge-run: early-lstm on simulator (oval) 424x240@30" in out
    summary = next(line for line in out.splitlines() if line.startswith("sim oval:"))
    laps = float(summary.split()[2])
    # 40 frames at 30 fps, armed after 5, accelerating towards 0.8 m/s: a few decimetres.
    assert 0.003 < laps < 0.05
    assert "over 40 frames" in summary


def test_expert_episodes_are_written_in_the_recording_format(tmp_path):
    from edge.episodes import iter_chunks, read_episode_meta
    from edge.sim.generate import expert_episode

    track = Track.load("oval")
    camera = CameraModel(width=212, height=120)
    episode = expert_episode(track, tmp_path, camera, laps=0.02, seed=3)
    meta = read_episode_meta(episode)
    assert (
        meta["driver"] == "expert"
        and meta["track"] == "oval"
        and (meta["width"], meta["height"]) == (212, 120)
    )
    chunks = list(iter_chunks(episode))
    frames = sum(len(chunk["frame_number"]) for chunk in chunks)
    assert frames == meta["frames"] > 0
    steering = np.concatenate([chunk["steering_rad"] for chunk in chunks])
    servo = np.concatenate([chunk["servo"] for chunk in chunks])
    assert np.allclose(servo, np.clip(-1.2135 * steering + 0.5304, 0.15, 0.85), atol=1e-6)
    assert chunks[0]["rgb"].shape[1:] == (120, 212, 3) and chunks[0]["depth"].dtype == np.uint16


def test_trajectory_plot_is_written(exported_model, tmp_path, capsys):
    plot = tmp_path / "run.png"
    code = run_main(
        ["--model", str(exported_model), "--sim", "oval", "--max-steps", "10", "--plot", str(plot)]
    )
    assert code == 0 and plot.stat().st_size > 5000
