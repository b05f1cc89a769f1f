"""Simulator core: track files, the car's motion, the expert's laps, crashes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.sim.car import CarState
from edge.sim.expert import PurePursuit
from edge.sim.progress import drive, start_state
from edge.sim.track import Track, TrackError, _catmull_rom_closed, available

SHIPPED = available()


def minimum_radius(track: Track, chord_m: float = 0.3) -> float:
    step = max(int(chord_m / 0.05), 1)
    a, b, c = track.centreline, np.roll(track.centreline, -step, 0), np.roll(track.centreline, -2 * step, 0)
    ab, bc, ca = np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)
    area2 = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    return float(np.min(ab * bc * ca / np.maximum(2 * area2, 1e-12)))


def test_five_training_layouts_and_a_test_layout_are_shipped():
    assert {"oval", "kidney", "hairpin", "chicane", "technical", "test-hall"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_tracks_are_closed_and_drivable(name):
    track = Track.load(name)
    assert 15 < track.length_m < 80  # procedural layouts run to 80 m
    assert np.linalg.norm(track.centreline[-1] - track.centreline[0]) < 0.1
    # the car turns no tighter than wheelbase / tan(max steering) = 0.78 m
    assert minimum_radius(track) > 0.9


def test_projection_gives_arc_length_and_signed_offset():
    track = Track.load("oval")
    s = 5.0
    point, heading = track.point_at(s), track.heading_at(s)
    left = point + 0.3 * np.array([-math.sin(heading), math.cos(heading)])
    projected_s, lateral, _ = track.project(left)
    assert projected_s == pytest.approx(s, abs=0.02) and lateral == pytest.approx(0.3, abs=0.01)


@pytest.mark.parametrize("name", SHIPPED)
@pytest.mark.parametrize("reverse", [False, True], ids=["forward", "reverse"])
def test_the_expert_drives_a_lap_without_crashing(name, reverse):
    track = Track.load(name)
    track = track.reversed() if reverse else track
    expert = PurePursuit(track, seed=1)
    result = drive(track, expert.steering, duty=0.09, duration_s=120, stop_after_laps=1.0)
    assert not result.crashed, f"crashed at {result.crash_position}"
    assert result.laps >= 1.0
    assert np.abs(result.steering_rad).max() <= 0.4


def straight_track() -> Track:
    points = np.array([[0, 0], [5, 0], [10, 0], [15, 0], [20, 0], [22, 5], [20, 10], [0, 10], [-2, 5]], float)
    return Track("straight", _catmull_rom_closed(points, 0.05), width_m=1.2)


def test_driving_straight_into_the_wall_crashes_where_geometry_says():
    track = straight_track()
    heading = math.radians(30)
    state = CarState(6.0, 0.0, heading)
    result = drive(track, lambda state, dt: 0.0, duty=0.05, duration_s=10, dt=1 / 100, state=state)
    assert result.crashed
    # The car's side (0.15 m) meets the wall (0.6 m) when the centre is 0.45 m off the line.
    expected_x = 6.0 + 0.45 / math.tan(heading)
    x, y = result.crash_position
    assert x == pytest.approx(expected_x, abs=0.03) and y == pytest.approx(0.45, abs=0.02)
    assert result.crash_s == pytest.approx(track.project((expected_x, 0.0))[0], abs=0.05)


def test_speed_follows_duty_with_the_motor_lag():
    track = straight_track()
    result = drive(
        track, lambda state, dt: 0.0, duty=0.05, duration_s=0.2, dt=0.01, state=CarState(5.5, 0.0, 0.0)
    )
    # After one time constant (0.2 s) the car reaches 1 − 1/e of 0.5 m/s.
    travelled = result.trajectory[-1, 0] - 5.5
    expected = 0.5 * (0.2 - 0.2 * (1 - math.exp(-1)))  # ∫ v = v∞ (t − τ (1 − e^(−t/τ)))
    assert travelled == pytest.approx(expected, rel=0.05)


def test_bad_track_files_are_named(tmp_path):
    with pytest.raises(TrackError, match="no such track; shipped tracks: "):
        Track.load("nowhere")
    path = tmp_path / "bad.json"
    path.write_text('{"control_points": [[0, 0], [1, 0]], "width_m": 1.0}')
    with pytest.raises(TrackError, match="at least 4"):
        Track.load(path)


def test_start_state_is_on_the_centreline_facing_along_it():
    track = Track.load("kidney")
    state = start_state(track, 3.0)
    s, lateral, _ = track.project((state.x, state.y))
    assert s == pytest.approx(3.0, abs=0.02) and abs(lateral) < 0.01


def test_the_sim_table_is_the_simulators_the_car_carries_it_unread_and_the_simulator_checks_it():
    from edge.sim.settings import sim_settings
    from runtime.config import load_config
    from runtime.errors import ConfigError

    odd = load_config(None, {"sim.laps": 0.0, "sim.no_such_key": 1})  # the car does not read [sim]
    assert odd.sim == {"laps": 0.0, "no_such_key": 1}
    with pytest.raises(ConfigError, match=r"unknown config key sim.no_such_key; \[sim\] has track"):
        sim_settings(odd)
    with pytest.raises(ConfigError, match=r"sim.laps = 0.0 is out of range"):
        sim_settings(load_config(None, {"sim.laps": 0.0}))
    with pytest.raises(ConfigError, match=r"sim.laps = 'two': expected a float"):
        sim_settings(load_config(None, {"sim.laps": "two"}))
    with pytest.raises(ConfigError, match=r"sim.delivered_fps = 31.0 is out of range"):
        sim_settings(load_config(None, {"sim.delivered_fps": 31}))  # past camera.fps
    settings = sim_settings(load_config(None, {"sim.track": "oval", "sim.laps": 3}))
    assert (settings.track, settings.laps, settings.renderer) == ("oval", 3.0, "gl")
