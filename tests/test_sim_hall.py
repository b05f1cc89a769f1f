"""How the simulated hall looks (edge.sim.hall), procedural layouts (edge.sim.layouts) and
randomized training drives (edge.sim.generate)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from edge.sim.camera_model import CameraModel  # noqa: E402
from edge.sim.hall import Hall, HallError  # noqa: E402
from edge.sim.layouts import TEST_SEEDS, TRAINING_SEEDS, random_layout, write_layout  # noqa: E402
from edge.sim.progress import start_state  # noqa: E402
from edge.sim.track import Track  # noqa: E402
from edge.sim.world import World  # noqa: E402

CAMERA = CameraModel(width=106, height=60, depth_noise_at_1m_m=0.0, hole_fraction=0.0)


def _pipe_colours(world: World) -> dict[str, set[tuple]]:
    colours = {}
    for side, bodies in world.scene.pipe_bodies.items():
        colours[side] = {
            tuple(np.round(world.p.getVisualShapeData(body, physicsClientId=world.client)[0][7], 3))
            for body in bodies
        }
    return colours


def test_the_paper_hall_has_like_pipes_the_classic_one_tells_the_sides_by_colour():
    track = Track.load("oval")
    with World(track, CAMERA, hall=Hall.preset("paper")) as world:
        paper = _pipe_colours(world)
        assert world.scene.clutter, "the paper's hall has things standing around the track"
    assert paper["left"] == paper["right"] and len(paper["left"]) == 1
    with World(track, CAMERA, hall=Hall.preset("classic")) as world:
        classic = _pipe_colours(world)
        assert world.scene.clutter == []
    assert classic["left"] != classic["right"]


def test_clutter_keeps_out_of_the_track_by_its_clearance():
    track = Track.load("kidney")
    hall = Hall(boxes=25, people=15, clearance_m=0.5, seed=3)
    with World(track, CAMERA, hall=hall) as world:
        assert len(world.scene.clutter) > 20
        for centre, radius in world.scene.clutter:
            nearest = np.min(np.linalg.norm(track.centreline - centre, axis=1))
            assert nearest - radius > track.width_m / 2 + 0.5


def test_exposure_and_white_balance_scale_the_rendered_colours():
    track = Track.load("oval")
    state = start_state(track, 3.0)
    with World(track, CAMERA, hall=Hall(exposure=1.0, boxes=0, people=0)) as world:
        plain = world.render(state)[0].astype(float)
    with World(
        track, CAMERA, hall=Hall(exposure=0.8, white_balance=(1.0, 1.0, 0.5), boxes=0, people=0)
    ) as world:
        dimmed, depth = world.render(state)
    ratio = dimmed.reshape(-1, 3).mean(axis=0) / plain.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(ratio, [0.8, 0.8, 0.4], atol=0.02)
    assert depth.max() > 0


@pytest.mark.parametrize("floor", ["plain", "tiles"])
def test_a_floor_tint_colours_the_floor(floor):
    track = Track.load("oval")
    state = start_state(track, 3.0)
    frames = []
    for tint in ((1.0, 1.0, 1.0), (1.0, 0.5, 0.25)):
        hall = Hall(floor=floor, floor_shade=0.8, floor_rgb=tint, boxes=0, people=0)
        with World(track, CAMERA, hall=hall) as world:
            frames.append(world.render(state)[0][-8:].astype(float))  # the floor before the car
    ratio = np.median(frames[1] / np.maximum(frames[0], 1), axis=(0, 1))
    np.testing.assert_allclose(ratio, [1.0, 0.5, 0.25], atol=0.04)


def test_randomized_halls_draw_any_pipe_hue_and_every_floor():
    rng = np.random.default_rng(1)
    halls = [Hall.randomized(rng) for _ in range(300)]
    hues = {int(np.argmax(hall.pipe_rgb)) for hall in halls if np.ptp(hall.pipe_rgb) > 0.3}
    assert hues == {0, 1, 2}  # red-, green- and blue-dominant pipes all drawn
    assert {hall.floor for hall in halls} == {"concrete", "tiles", "carpet", "linoleum", "plain"}
    assert any(hall.right_pipe_rgb for hall in halls) and any(not hall.right_pipe_rgb for hall in halls)
    assert min(hall.exposure * hall.ambient for hall in halls) < 0.15  # as dim as a dark hall


def test_randomized_halls_differ_and_render():
    rng = np.random.default_rng(0)
    halls = [Hall.randomized(rng) for _ in range(4)]
    assert len({hall.pipe_rgb for hall in halls}) == 4 and len({hall.light_direction for hall in halls}) == 4
    track = Track.load("oval")
    means = []
    for hall in halls[:2]:
        with World(track, CAMERA, hall=hall) as world:
            means.append(world.render(start_state(track))[0].mean())
    assert abs(means[0] - means[1]) > 1.0


def test_a_track_file_picks_its_hall_and_bad_ones_are_refused():
    assert Hall.of({}) == Hall.preset("paper")
    assert Hall.of({"hall": "classic"}) == Hall.preset("classic")
    assert Hall.of({"hall": {"pipe_rgb": [0.1, 0.2, 0.3], "boxes": 2}}).pipe_rgb == (0.1, 0.2, 0.3)
    with pytest.raises(HallError, match="unknown preset 'disco'"):
        Hall.of({"hall": "disco"})
    with pytest.raises(HallError, match="unknown keys colour"):
        Hall.of({"hall": {"colour": 1}})
    with pytest.raises(HallError, match="choose one of concrete"):
        Hall(floor="lava")


def test_layouts_are_seeded_feasible_and_the_shipped_test_layouts_are_their_seeds(tmp_path):
    first, points = random_layout(TEST_SEEDS[0])
    again, same = random_layout(TEST_SEEDS[0])
    assert points == same and np.array_equal(first.centreline, again.centreline)
    assert random_layout(TEST_SEEDS[1])[1] != points
    assert 0.9 <= first.width_m <= 1.5
    written = Track.load(write_layout(7, tmp_path / "mine.json"))
    assert written.length_m == pytest.approx(random_layout(7)[0].length_m)
    assert json.loads((tmp_path / "mine.json").read_text())["hall"] == "paper"
    for seed in TEST_SEEDS:
        shipped = Track.load(f"gen-test-{seed}")
        assert shipped.extras["seed"] == seed
        assert np.allclose(shipped.centreline, random_layout(seed)[0].centreline)
    assert min(TEST_SEEDS) < TRAINING_SEEDS > max(TEST_SEEDS)


def test_randomized_drives_record_their_hall_and_use_training_layouts_only(tmp_path):
    from edge.episodes import read_episode_meta
    from edge.sim.generate import generate

    episodes = generate([], tmp_path, CAMERA, laps=0.01, seed=2, randomize=True, layouts=1)
    metas = [read_episode_meta(episode) for episode in episodes]
    assert [meta["track"] for meta in metas] == [
        f"gen-{TRAINING_SEEDS + 200}",
        f"gen-{TRAINING_SEEDS + 200}-reversed",
    ]
    assert metas[0]["hall"] != metas[1]["hall"]
    assert metas[0]["camera"] != metas[1]["camera"]
    assert all(meta["frames"] > 0 for meta in metas)


def stadium(radius_m: float, straight_m: float = 4.0) -> np.ndarray:
    """Control points of two half circles of `radius_m` joined by straights (anti-clockwise)."""
    angles = np.linspace(-np.pi / 2, np.pi / 2, 24, endpoint=False)
    right = np.stack((straight_m / 2 + radius_m * np.cos(angles), radius_m * np.sin(angles)), axis=1)
    return np.concatenate((right, -right))


def test_the_layouts_tightest_bend_is_the_cars_turning_limit_at_the_training_speed():
    from edge.sim.expert import ExpertDrive
    from edge.sim.layouts import MIN_BEND_RADIUS_M, WALL
    from edge.sim.track import SAMPLE_M, _catmull_rom_closed

    def laps(radius_m: float) -> bool:  # left-hand hairpins, the car's tighter side
        track = Track("stadium", _catmull_rom_closed(stadium(radius_m), SAMPLE_M), 1.2, dict(WALL), {})
        drive = ExpertDrive(track, seed=0)
        for _ in drive.steps(drive.steps_for(1.05)):
            pass
        return not drive.progress.crashed and drive.progress.laps >= 1.0

    assert laps(MIN_BEND_RADIUS_M) and not laps(MIN_BEND_RADIUS_M - 0.1)


def test_striped_pipes_alternate_their_colours_along_the_track_and_are_never_drawn_for_training():
    track = Track.load("oval")
    hall = Hall(pipe_rgb=(0.9, 0.9, 0.9), pipe_stripe_rgb=(0.1, 0.1, 0.1), stripe_m=0.4)
    with World(track, CAMERA, hall=hall) as world:
        colours = _pipe_colours(world)
    assert colours["left"] == colours["right"] == {(0.9, 0.9, 0.9, 1.0), (0.1, 0.1, 0.1, 1.0)}
    rng = np.random.default_rng(0)
    assert all(Hall.randomized(rng).pipe_stripe_rgb is None for _ in range(500))
    with pytest.raises(HallError, match="stripe_m"):
        Hall(stripe_m=0.05)


def test_the_out_of_distribution_layouts_are_the_composed_generators_seeds_with_hairpins_and_s_bends():
    from edge.sim.layouts import composed_layout

    for seed in (1, 2, 3):
        shipped = Track.load(f"ood-layout-{seed}")
        track, _ = composed_layout(seed)
        assert np.allclose(shipped.centreline, track.centreline, atol=1e-3)
        heading = np.unwrap(np.arctan2(track.tangent[:, 1], track.tangent[:, 0]))
        step = int(1.0 / 0.05)  # turning over a metre of track
        turn = heading[step:] - heading[:-step]
        assert turn.max() > 0.3 and turn.min() < -0.3, "bends both ways"
        window = int(5.0 / 0.05)  # a hairpin: 150 degrees within 5 m
        assert np.max(np.abs(heading[window:] - heading[:-window])) > np.radians(150)
