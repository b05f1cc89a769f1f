"""DAgger in the simulator: the expert beside the model labels what it drives into and takes the
wheel past its limit, the drives reach a dataset that trains only, and the loop runs its rounds
from one call and resumes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from edge.dagger import DaggerError, DaggerSettings, Run, drive, layout_file, write_comparison  # noqa: E402
from edge.data.build import aggregate, build_dataset  # noqa: E402
from edge.data.formats.episode import episode_recording  # noqa: E402
from edge.data.loader import dataset_split, read_manifest, split_recordings  # noqa: E402
from edge.episodes import DRIVER_PERSON, iter_chunks, read_episode_meta  # noqa: E402
from edge.sim.car import CarState  # noqa: E402
from edge.sim.expert import HAND_BACK_S, ExpertPad, Takeover  # noqa: E402
from edge.sim.layouts import random_layout, tightest_bends  # noqa: E402
from edge.sim.track import Track  # noqa: E402

TINY = dict(architecture="early-lstm", padded=True, epochs=1, patience=3, learning_rate=3e-3)


def _beside(track: Track, s: float, lateral: float, yaw_off: float = 0.0) -> CarState:
    x, y = track.point_at(s)
    heading = track.heading_at(s)
    return CarState(x - lateral * math.sin(heading), y + lateral * math.cos(heading), heading + yaw_off)


def test_the_expert_takes_over_past_its_limit_and_hands_back_near_the_centreline():
    track = Track.load("oval")
    expert = Takeover(track, limit_m=0.3, limits_rad=(-0.3, 0.3))
    expert.observe(_beside(track, 2.0, 0.1), 0.0, 1 / 30)
    assert not expert.taking_over  # within the limit: the model drives
    expert.observe(_beside(track, 2.1, 0.35), 0.1, 1 / 30)
    assert expert.taking_over and expert.label < 0  # left of the line: it steers right, back
    expert.observe(_beside(track, 2.2, 0.02), 0.1 + HAND_BACK_S / 2, 1 / 30)
    assert expert.taking_over  # held for at least HAND_BACK_S
    expert.observe(_beside(track, 2.3, 0.02), 0.2 + HAND_BACK_S, 1 / 30)
    assert not expert.taking_over
    expert.observe(_beside(track, 2.4, 0.0, yaw_off=0.8), 1.0, 1 / 30)
    assert expert.taking_over  # heading off the track's way is a takeover too


def test_the_expert_pad_presses_the_dead_man_after_the_start_and_overrides_while_it_takes_over():
    track = Track.load("oval")
    expert = Takeover(track, limit_m=0.3, limits_rad=(-0.3, 0.3))
    pad = ExpertPad(expert)
    expert.observe(_beside(track, 2.0, 0.4), 0.0, 1 / 30)
    first, second = pad.poll(), pad.poll()
    assert not first.deadman and not first.override  # held since the start would not arm
    assert second.deadman and second.override and second.steering_rad == expert.label


def test_tight_layouts_bend_down_to_the_turning_limit_both_ways():
    track, _ = random_layout(30_000, tight=True)
    left, right = tightest_bends(track)
    assert min(left, right) < 0.95 and max(left, right) < 1.25
    standard = min(tightest_bends(random_layout(1000)[0]))
    assert standard >= 0.9  # the training generator's own bends stop at MIN_BEND_RADIUS_M


@pytest.fixture(scope="module")
def tiny_start(tiny_dataset, tmp_path_factory):
    """A checkpoint of the tiny dataset's model (one epoch) and its exported file."""
    from edge.train.trainer import TrainSettings, train
    from export.onnx_export import export_checkpoint

    root = tmp_path_factory.mktemp("dagger-start")
    result = train(tiny_dataset, root / "run", TrainSettings(**TINY), progress=False)
    export_checkpoint(result.best_checkpoint, root / "start.onnx", parity_steps=2)
    return result.best_checkpoint, root / "start.onnx"


def test_a_drive_with_the_expert_records_its_labels_who_drove_and_the_takeovers(tiny_start, tmp_path):
    _, model = tiny_start
    track = layout_file(30_000, False, tmp_path / "layouts")
    result = drive(model, track, laps=0.08, takeover_m=0.05, record=tmp_path / "rec")
    assert result["takeovers"] >= 1 and 0 < result["expert_frames"] < result["frames"]
    (episode,) = (tmp_path / "rec").glob("episode-*")
    meta = read_episode_meta(episode)
    chunks = list(iter_chunks(episode))
    frames = {
        key: np.concatenate([chunk[key] for chunk in chunks])
        for key in ("driver", "steering_rad", "model_steering_rad")
    }
    assert meta["labels"] == "expert" and meta["driver"] == "model" and meta["integrity"]["ok"]
    assert len(meta["takeovers_ms"]) == result["takeovers"]
    person = frames["driver"] == DRIVER_PERSON
    assert person.sum() == result["expert_frames"]
    # The label is the expert's, not what the model asked where it drove.
    model_drove = ~person & np.isfinite(frames["model_steering_rad"])
    assert not np.allclose(frames["steering_rad"][model_drove], frames["model_steering_rad"][model_drove])
    build_dataset([episode_recording(episode)], tmp_path / "dataset", downscale=2, correction_weight=3.0)
    manifest = read_manifest(tmp_path / "dataset")
    assert manifest["weighted"] and manifest["recordings"][0]["takeovers"] == result["takeovers"]
    shard = np.load(tmp_path / "dataset" / manifest["shards"][0]["file"])
    assert set(np.unique(shard["weight"])) <= {1.0, 3.0}
    assert np.all((shard["weight"] == 3.0) == (shard["driver"] == DRIVER_PERSON))


def test_the_aggregate_keeps_the_base_split_and_puts_dagger_drives_in_training_only(tiny_dataset, tmp_path):
    aggregate(tiny_dataset, [tiny_dataset], tmp_path / "all")
    manifest = read_manifest(tmp_path / "all")
    base = len(read_manifest(tiny_dataset)["recordings"])
    split = dataset_split(manifest, seed=0)
    drawn = split_recordings(base, seed=0)
    assert split["val"] == drawn["val"] and split["test"] == drawn["test"]
    assert split["train"] == sorted(drawn["train"] + list(range(base, 2 * base)))
    shard = manifest["shards"][-1]
    assert (tmp_path / "all" / shard["file"]).resolve().parent == tiny_dataset.resolve()


def test_dagger_runs_its_rounds_from_one_call_resumes_and_refuses_other_settings(
    tiny_start, tiny_dataset, tmp_path
):
    checkpoint, _ = tiny_start
    settings = DaggerSettings(rounds=1, layouts=1, laps=0.05, takeover_m=0.05, epochs=1, max_train_windows=4)
    out = tmp_path / "run"
    state = Run(out, checkpoint, tiny_dataset, settings, say=lambda _: None).run()
    (summary,) = state["rounds"]
    assert len(summary["drives"]) == 2  # one layout, both ways round
    assert summary["dataset"]["recordings"] == 2 and summary["dataset"]["takeovers"] >= 1
    assert (out / "model.onnx").is_file() and (out / "report.md").is_file()
    assert (out / "rounds.md").read_text().startswith("| round | drives |") and (out / "dagger.png").is_file()
    assert not (out / "round-0" / "episodes").exists()  # built, then removed
    trained = (out / "round-0" / "train" / "best.pt").stat().st_mtime_ns
    drives = json.loads((out / "dagger.json").read_text())["rounds"][0]["drives"]
    Run(out, checkpoint, tiny_dataset, settings, say=lambda _: None).run()  # again: nothing redone
    assert (out / "round-0" / "train" / "best.pt").stat().st_mtime_ns == trained
    assert json.loads((out / "dagger.json").read_text())["rounds"][0]["drives"] == drives
    other = DaggerSettings(**{**settings.__dict__, "takeover_m": 0.2})
    with pytest.raises(DaggerError, match="other settings"):
        Run(out, checkpoint, tiny_dataset, other).run()


def test_the_comparison_says_k_of_n_and_which_layouts_only_one_model_laps(tmp_path):
    def row(model, track, lapped):
        laps, crash = (2.0, None) if lapped else (0.6, 0.6)
        return {"model": f"/m/{model}.onnx", "track": track, "lapped": lapped, "laps": laps,
                "crash_fraction": crash, "tightest_bend_m": {"left": 0.8, "right": 1.1}}  # fmt: skip

    rows = [row("before", "gen-1", False), row("after", "gen-1", True),
            row("before", "gen-2", True), row("after", "gen-2", True)]  # fmt: skip
    text = write_comparison(rows, tmp_path).read_text()
    assert "| m/after.onnx | 2 of 2 |" in text and "| m/before.onnx | 1 of 2 |" in text
    assert "Only m/after.onnx laps: gen-1." in text and "Only m/before.onnx laps: none." in text
    assert "0.60 laps, crashed at 60 %" in text
