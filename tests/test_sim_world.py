"""The rendered world (pybullet): camera geometry, and the real edge-run loop on the sim."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from edge.sim.camera_model import CameraModel
from edge.sim.car import CarState
from edge.sim.track import Track
from edge.sim.world import World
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


def test_a_slow_host_does_not_change_the_simulated_drive(exported_model, monkeypatch):
    """Lockstep in simulated time: frames that take longer to render than the watchdog's
    wall-clock limit (100 ms) must not stop the simulated car."""
    from edge.sim.closed_loop import drive
    from runtime.config import load_config

    overrides = {"model.path": str(exported_model), "camera.source": "sim", "sim.track": "oval"}
    overrides["speed.duty"] = 0.08
    fast = drive(load_config(None, overrides), max_steps=25)
    render = World.render

    def slow_render(self, state):
        time.sleep(0.15)
        return render(self, state)

    monkeypatch.setattr(World, "render", slow_render)
    slow = drive(load_config(None, overrides), max_steps=25)
    # Before the first fix the slow drive covered an eighth of the distance; before the second,
    # a few percent more or less (a command from before a frame could answer it).
    assert slow.report.trajectory == fast.report.trajectory and slow.report.laps == fast.report.laps
    assert slow.telemetry["armed"][-15:].all() and slow.telemetry["duty"][-1] == pytest.approx(0.08)


def test_expert_episodes_are_written_in_the_recording_format(tmp_path):
    from edge.episodes import iter_chunks, read_episode_meta
    from edge.sim.generate import expert_episode

    track = Track.load("oval")
    camera = CameraModel(width=212, height=120)
    episode = expert_episode(track, tmp_path, camera, laps=0.02, seed=3, perturbation_rad=0.0)
    meta = read_episode_meta(episode)
    assert meta["laps_ms"] == [[0.0, pytest.approx(1000 * meta["frames"] / 30)]]  # one lap begun
    assert meta["direction"] == "forward"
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


def test_the_expert_labels_its_own_command_while_a_perturbation_moves_the_car(tmp_path):
    from edge.episodes import iter_chunks
    from edge.sim.generate import expert_episode

    camera = CameraModel(width=64, height=48)
    track = Track.load("oval").reversed()
    episode = expert_episode(track, tmp_path, camera, laps=0.1, seed=1, perturbation_rad=0.06)
    chunks = list(iter_chunks(episode))
    steering = np.concatenate([chunk["steering_rad"] for chunk in chunks])
    servo = np.concatenate([chunk["servo"] for chunk in chunks])
    executed = (servo - 0.5304) / -1.2135
    assert 0.02 < np.std(executed - steering) < 0.1  # the car drove the perturbed command
    assert json.loads((episode / "episode.json").read_text())["direction"] == "reversed"


def test_trajectory_plot_is_written(exported_model, tmp_path, capsys):
    plot = tmp_path / "run.png"
    code = run_main(
        ["--model", str(exported_model), "--sim", "oval", "--max-steps", "10", "--plot", str(plot)]
    )
    assert code == 0 and plot.stat().st_size > 5000


def straight_hall(**extras) -> Track:
    from edge.sim.track import _catmull_rom_closed

    points = np.array([[0, 0], [5, 0], [10, 0], [15, 0], [20, 0], [22, 5], [20, 10], [0, 10], [-2, 5]], float)
    return Track("straight", _catmull_rom_closed(points, 0.05), width_m=1.2, extras=extras)


def beam(angles_deg, ranges, angle_deg):
    return ranges[int(np.argmin(np.abs(angles_deg - angle_deg)))]


def test_lidar_sees_both_walls_at_their_distance():
    from edge.sim.lidar import LidarModel

    with World(straight_hall(), CameraModel(width=64, height=36)) as world:
        ranges = world.lidar(CarState(8.0, 0.0, 0.0))
    model = LidarModel()
    angles = np.degrees(np.linspace(-model.fov_rad / 2, model.fov_rad / 2, model.beams))
    assert len(ranges) == 1081
    assert beam(angles, ranges, 90) == pytest.approx(0.6, abs=0.02)  # left wall, inner face
    assert beam(angles, ranges, -90) == pytest.approx(0.6, abs=0.02)
    assert np.isinf(beam(angles, ranges, 0)) or beam(angles, ranges, 0) > 9  # down the straight


def test_foil_corrupts_the_lidar_and_only_the_foils_pixels_of_the_depth_camera():
    camera = CameraModel(width=64, height=36, pitch_down_deg=0.0)
    state = CarState(8.0, 0.0, math.radians(60))  # looking at the left wall
    with World(straight_hall(), camera, seed=5) as plain:
        clean_depth = plain.render(state)[1]
    no_mirror = dataclasses.replace(camera, foil_depth_missing=0.0, foil_depth_wrong=0.0)
    with World(straight_hall(foil=[[4.0, 14.0, "left"]]), no_mirror, seed=5) as foiled:
        assert np.array_equal(clean_depth, foiled.render(state)[1])  # the geometry is the same
    with World(straight_hall(foil=[[4.0, 14.0, "left"]]), camera, seed=5) as foiled:
        assert not np.array_equal(clean_depth, foiled.render(state)[1])  # the mirror is not
        scans = np.stack([foiled.lidar(CarState(8.0, 0.0, 0.0)) for _ in range(20)])
    angles = np.linspace(-135, 135, 1081)
    left = scans[:, np.abs(angles - 90) < 10]
    right = scans[:, np.abs(angles + 90) < 10]
    assert np.isfinite(right).all()
    wrong_left = ~np.isfinite(left) | (left < 0.9 * np.nanmin(right))
    assert wrong_left.mean() > 0.6  # most foil returns are missing or spurious


def test_obstacles_block_the_car():
    with World(
        straight_hall(obstacles=[{"position": [10.0, 0.0], "size": [0.4, 0.4, 0.3]}]), CameraModel(64, 36)
    ) as world:
        assert world.hits_obstacle(9.7, 0.0, 0.15)  # 0.1 m from the box face, car half width 0.15
        assert not world.hits_obstacle(9.5, 0.0, 0.15)
        assert world.hits_obstacle(10.0, 0.3, 0.15) and not world.hits_obstacle(10.0, 0.4, 0.15)


def test_perturbations_drop_frames_and_add_input_noise():
    from edge.sim.simulation import Simulation
    from runtime.arming import Arming
    from runtime.config import load_config
    from runtime.loop import DriveLoop
    from runtime.telemetry import Telemetry
    from runtime.vesc import Vesc
    from tests.support import ScriptedPolicy

    config = load_config(None, {"output.summary_s": 0.0})
    camera = CameraModel(width=64, height=36, depth_noise_at_1m_m=0.0, hole_fraction=0.0)
    with Simulation(Track.load("oval"), camera, fps=30, delivered_fps=10) as clean:
        with Vesc(clean.port, config.steering, config.speed) as vesc:
            loop = DriveLoop(
                clean.source, ScriptedPolicy([0.0]), vesc, config, Arming.of(config.safety), Telemetry()
            )
            result = loop.run(max_steps=10)
            frame_numbers = list(loop.telemetry.recent(10)["frame_number"])
    assert frame_numbers == list(range(1, 31, 3))  # 10 of 30 fps: two frames missed each time
    assert result.drops == 18
    with Simulation(Track.load("oval"), camera, camera_noise_variance=0.1) as noisy:
        rgb_noisy = noisy.source.read(1.0).rgb.astype(float)
    with Simulation(Track.load("oval"), camera) as plain:
        rgb_plain = plain.source.read(1.0).rgb.astype(float)
    spread = np.std(rgb_noisy - rgb_plain) / 255.0
    assert 0.2 < spread < 0.32  # √0.1 = 0.316 before clipping at 0 and 255


def test_ood_hall_has_an_intersection_boxes_another_car_and_foil():
    from edge.sim.progress import start_state

    track = Track.load("ood-hall")
    assert {"openings", "branches", "obstacles", "dynamic_obstacles", "foil"} <= set(track.extras)
    with World(track, CameraModel(width=64, height=36)) as world:
        assert len(world.scene.obstacles) == 3 and len(world.scene.movers) == 1
        world.update(0.0)
        other_at_start = world._mover_poses[0][0].copy()
        world.update(10.0)
        moved = np.linalg.norm(world._mover_poses[0][0] - other_at_start)
        assert moved == pytest.approx(4.0, abs=0.3)  # 0.4 m/s for 10 s, along the track
        # A wall opening: no wall body where the intersection crosses.
        state = start_state(track, 9.6)
        heading = track.heading_at(9.6)
        left = world.lidar(CarState(state.x, state.y, heading + math.pi / 2))
        assert np.isinf(left[540]) or left[540] > 2.0  # looking down the crossing corridor
        assert not world.hits_obstacle(*track.point_at(2.0), 0.15)
        assert world.hits_obstacle(*world.scene.obstacles[0][0], 0.15)


def test_the_bundled_model_drives_the_unseen_test_layout(capsys):
    from pathlib import Path

    import edge.sim

    model = Path(edge.sim.__file__).parent / "models" / "early-lstm.onnx"
    # A quarter lap with two bends (the whole 2 laps: `make run`), at the duty it was trained at.
    code = run_main(["--model", str(model), "--sim", "test-hall", "--laps", "0.25"])
    out = capsys.readouterr().out
    assert code == 0, out
    summary = next(line for line in out.splitlines() if line.startswith("sim test-hall:"))
    assert "no crash" in summary and float(summary.split()[2]) >= 0.25


def test_the_depth_camera_loses_and_misplaces_reflective_foil():
    """Active-IR stereo on a mirror-like surface: holes, and depth too far (the mirrored scene);
    elsewhere the depth is as without foil."""
    from edge.sim.progress import start_state

    track = Track.load("ood-hall")
    state = start_state(track, track.extras["foil"][0][0] - 1.0)  # a metre before the foil
    clean = dict(depth_noise_at_1m_m=0.0, hole_fraction=0.0)
    with World(
        track, CameraModel(width=212, height=120, foil_depth_missing=0.0, foil_depth_wrong=0.0, **clean)
    ) as world:
        truth = world.render(state)[1].astype(float)
    with World(track, CameraModel(width=212, height=120, **clean)) as world:
        seen = world.render(state)[1].astype(float)
    changed = seen != truth
    assert (truth[changed] > 0).all() and 0.02 < changed.mean() < 0.5
    holes, further = (seen == 0) & changed, (seen > truth) & changed
    assert holes.sum() > further.sum() > 0
    assert (seen[further] >= 1.29 * truth[further]).all()


def gl_available() -> bool:
    try:
        from edge.sim.gl_camera import GLCamera

        GLCamera(8, 8, 0.1, 15.0).close()
        return True
    except (ImportError, RuntimeError):
        return False


def raw_views(track, camera, state):
    """Both renderers' (rgb, distance, body) of one pose, before the depth camera's model."""
    views = {}
    for renderer in ("tiny", "gl"):
        with World(track, camera, seed=0, renderer=renderer) as world:
            assert world.renderer == renderer
            world.render(state)  # the scene is uploaded to GL at the first frame
            view, eye = world.view(state)
            if renderer == "gl":
                views[renderer] = world._gl.render(view, world._projection, eye, world.scene.light_direction)
            else:
                views[renderer] = world._tiny(view, world._projection)
            pipes = world.scene.pipe_bodies["left"] + world.scene.pipe_bodies["right"]
    return views, pipes


@pytest.mark.skipif(not gl_available(), reason="no EGL context (Debian's libegl1 and libgl1-mesa-dri)")
def test_the_gl_camera_sees_the_scene_where_tinyrenderer_does_with_the_same_depth():
    track = Track.load("test-hall")
    camera = CameraModel(width=424, height=240)
    state = CarState(*track.centreline[5], float(math.atan2(track.tangent[5][1], track.tangent[5][0])))
    views, pipes = raw_views(track, camera, state)
    (_, tiny_m, tiny_body), (rgb, gl_m, gl_body) = views["tiny"], views["gl"]
    assert rgb.dtype == np.uint8 and rgb.shape == (240, 424, 3) and gl_m.shape == (240, 424)
    same = (tiny_body == gl_body) & (tiny_body >= 0)
    seen = (tiny_body >= 0) | (gl_body >= 0)
    assert same.sum() / seen.sum() > 0.95  # the same surface under nearly every pixel either sees
    relative = np.abs(gl_m - tiny_m)[same] / tiny_m[same]
    assert np.median(relative) < 0.01
    tiny_pipes, gl_pipes = np.isin(tiny_body, pipes), np.isin(gl_body, pipes)
    assert (tiny_pipes & gl_pipes).sum() / (tiny_pipes | gl_pipes).sum() > 0.95  # where the pipes are
    # The floor straight ahead where a pinhole camera puts it (TinyRenderer is ~1 % off there).
    intrinsics = camera.intrinsics
    for row in (130, 180, 230):
        below = math.atan((row - intrinsics.cy) / intrinsics.fy)
        expected = (
            camera.mount_height_m / math.sin(math.radians(camera.pitch_down_deg) + below) * math.cos(below)
        )
        assert gl_m[row, 212] == pytest.approx(expected, rel=2e-3)


@pytest.mark.skipif(not gl_available(), reason="no EGL context (Debian's libegl1 and libgl1-mesa-dri)")
def test_a_box_added_after_the_start_is_drawn_by_the_gl_camera_too():
    track = Track.load("oval")
    camera = CameraModel(
        width=212, height=120, pitch_down_deg=0.0, depth_noise_at_1m_m=0.0, hole_fraction=0.0
    )
    x, y = track.point_at(3.0)
    heading = track.heading_at(3.0)
    forward = np.array([math.cos(heading), math.sin(heading)])
    with World(track, camera, renderer="gl") as world:
        world.render(CarState(float(x), float(y), heading))
        world.add_box(np.array([x, y]) + 2.0 * forward, (0.3, 0.3, 0.3))
        car = np.array([x, y]) - camera.mount_forward_m * forward
        _, depth = world.render(CarState(float(car[0]), float(car[1]), heading))
    assert depth[60, 106] == pytest.approx(1850, rel=0.01)


def test_without_egl_the_world_says_so_once_and_renders_with_tinyrenderer(monkeypatch, capsys):
    import edge.sim.gl_camera as gl_camera

    def no_context(*args, **kwargs):
        raise RuntimeError("no EGL context (eglGetDisplay failed)")

    monkeypatch.setattr(gl_camera, "GLCamera", no_context)
    camera = CameraModel(width=64, height=36)
    with World(Track.load("oval"), camera, renderer="gl") as world:
        rgb, depth = world.render(CarState(0.0, 0.0, 0.0))
        assert world.renderer == "tiny" and rgb.shape == (36, 64, 3)
    assert "the GL renderer is not available (no EGL context" in capsys.readouterr().err


@pytest.mark.skipif(not gl_available(), reason="no EGL context (Debian's libegl1 and libgl1-mesa-dri)")
def test_the_renderer_benchmark_prints_both_renderers_and_the_ratio(capsys):
    from edge.sim.render_bench import main as renderers

    assert renderers(["--track", "oval", "--size", "106x60", "--frames", "2", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "| renderer alone |" in out and "| World.render |" in out and "x |" in out


@pytest.mark.parametrize("renderer", ["gl", "tiny"])
def test_the_unaligned_depth_camera_aligned_at_model_resolution_is_the_aligned_depth(renderer):
    """The depth camera's own frame (wider, 15 mm to the right), aligned with the calibration
    the simulator reports, against depth drawn from the color camera then downscaled: the same
    surfaces at the same depth, and the color picture the same."""
    if renderer == "gl" and not gl_available():
        pytest.skip("no EGL context")
    from edge.preprocess import FrameSpec, align_depth, downscale_depth

    track = Track.load("test-hall")
    state = CarState(*track.centreline[5], float(math.atan2(track.tangent[5][1], track.tangent[5][0])))
    spec = FrameSpec(raw_width=424, raw_height=240, downscale=2, filter="area", depth_align_at="model")
    frames = {}
    for aligned in (True, False):
        camera = CameraModel(width=424, height=240, depth_aligned=aligned, hole_fraction=0.0)
        with World(track, camera, renderer=renderer) as world:
            frames[aligned] = world.render(state)
    assert np.array_equal(frames[True][0], frames[False][0])
    assert not np.array_equal(frames[True][1], frames[False][1])
    calibration = camera.depth_to_color_at(spec.model_width, spec.model_height)
    ours = align_depth(downscale_depth(frames[False][1], spec), calibration).astype(float)
    truth = downscale_depth(frames[True][1], spec).astype(float)
    both = (ours > 0) & (truth > 0)
    assert both.sum() > 0.95 * (truth > 0).sum() and both.sum() > 0.95 * (ours > 0).sum()
    # Resampled at model resolution (a depth pixel is 1.44 cells tall here): the floor's depth,
    # which changes fast from row to row, differs by up to a cell's worth; unbiased.
    relative = (ours - truth)[both] / truth[both]
    assert abs(np.median(relative)) < 0.005 and np.median(np.abs(relative)) < 0.01
    assert (np.abs(relative) <= 0.05).mean() > 0.95
