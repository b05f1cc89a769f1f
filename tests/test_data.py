"""Dataset building from recorded episodes, and the 16-frame loader split by recording."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from edge.data.build import DatasetError, build_dataset
from edge.data.formats.episode import episode_recording
from edge.data.loader import SequenceDataset, split_recordings
from edge.preprocess import FrameSpec
from edge.preprocess_graph import Downscaler
from tests.support import record_episode

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


@pytest.mark.parametrize("filter", ["lanczos", "area"])
def test_episodes_become_downscaled_labelled_shards_with_a_manifest(tmp_path, filter):
    episode, pairs = record_episode(tmp_path / "episodes", 40, seed=1)
    report = build_dataset([episode_recording(episode)], tmp_path / "dataset", downscale=2, filter=filter)
    assert (report.recordings, report.frames) == (1, 40)
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    (recording,) = manifest["recordings"]
    assert recording["frames"] == 40 and recording["track"] == "t1" and recording["driver"] == "expert"
    assert recording["duty"] == 0.05  # the speed it was driven at, for the model's metadata
    spec = dataclasses.replace(SPEC, filter=filter)
    assert FrameSpec.from_dict(recording["frame_spec"]) == spec  # what training hands to the export
    with np.load(tmp_path / "dataset" / manifest["shards"][0]["file"]) as shard:
        assert shard["rgb"].shape == (40, 120, 212, 3)
        rgb, depth = Downscaler(spec)(*pairs[7])  # the graph the exported models run
        assert np.array_equal(shard["rgb"][7], rgb)
        assert np.array_equal(shard["depth"][7], depth)
        assert shard["steering_rad"] == pytest.approx(0.01 * np.arange(40), abs=1e-6)


def test_a_corrupt_chunk_is_named_and_earlier_recordings_are_kept(tmp_path):
    good, _ = record_episode(tmp_path / "episodes", 20, seed=1)
    bad, _ = record_episode(tmp_path / "episodes", 40, seed=2)
    chunk = sorted(bad.glob("chunk-*.npz"))[1]
    chunk.write_bytes(chunk.read_bytes()[:1000])
    with pytest.raises(DatasetError, match="chunk-00001.npz: corrupt chunk"):
        build_dataset([episode_recording(good), episode_recording(bad)], tmp_path / "dataset", downscale=2)
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert [r["frames"] for r in manifest["recordings"]] == [20] and manifest["complete"] is False
    assert (tmp_path / "dataset" / manifest["shards"][0]["file"]).exists()
    with pytest.warns(UserWarning, match="its build did not finish"):
        SequenceDataset(tmp_path / "dataset", recordings=[0])
    build_dataset([episode_recording(good)], tmp_path / "dataset", downscale=2)
    assert json.loads((tmp_path / "dataset" / "manifest.json").read_text())["complete"] is True


def test_split_by_recording_is_seeded_disjoint_and_60_20_20():
    split = split_recordings(10, seed=3)
    assert [len(split[k]) for k in ("train", "val", "test")] == [6, 2, 2]
    assert sorted(split["train"] + split["val"] + split["test"]) == list(range(10))
    assert split == split_recordings(10, seed=3) and split != split_recordings(10, seed=4)
    assert all(len(part) == 1 for part in split_recordings(3, seed=0).values())


def test_windows_are_16_frames_of_one_recording_in_model_units(tmp_path):
    first, _ = record_episode(tmp_path / "episodes", 40, seed=1)
    second, _ = record_episode(tmp_path / "episodes", 20, seed=2, steering_offset=5.0)
    build_dataset([episode_recording(first), episode_recording(second)], tmp_path / "dataset", downscale=2)
    dataset = SequenceDataset(tmp_path / "dataset", recordings=[0, 1])
    assert len(dataset) == 2 + 1  # 40 → two windows, 20 → one
    for index in range(len(dataset)):
        frames, steering = dataset[index]
        assert frames.shape == (16, 4, 120, 212) and steering.shape == (16,)
        assert 0.0 <= frames[:, :3].min() and frames[:, :3].max() <= 1.0
        assert (steering >= 5.0).all() or (steering < 5.0).all()  # never two recordings mixed
    assert 0.3 < float(dataset[0][0][:, 3].max()) < 4.5  # depth in metres
    only_second = SequenceDataset(tmp_path / "dataset", recordings=[1], with_depth=False)
    assert len(only_second) == 1 and only_second[0][0].shape == (16, 3, 120, 212)


def test_cli_builds_every_episode_of_a_record_directory(tmp_path, capsys):
    from edge.data.__main__ import main

    record_episode(tmp_path / "episodes", 16, seed=1)
    record_episode(tmp_path / "episodes", 16, seed=2)
    command = ["build", str(tmp_path / "episodes"), "--out", str(tmp_path / "dataset"), "--downscale", "2"]
    assert main([*command, "--filter", "area"]) == 0
    assert "2 recordings, 32 frames" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert {r["frame_spec"]["filter"] for r in manifest["recordings"]} == {"area"}
    assert main(["build", str(tmp_path / "nowhere"), "--out", str(tmp_path / "d2")]) == 2
    assert "nowhere: not an episode, a directory of episodes, a recording or a bag" in capsys.readouterr().err


def test_recorders_started_in_the_same_second_get_their_own_directories(tmp_path, monkeypatch):
    import time
    from pathlib import Path

    from runtime.frames import SourceInfo
    from runtime.record import EpisodeRecorder

    monkeypatch.setattr(time, "strftime", lambda pattern, *args: pattern.replace("%", ""))
    info = SourceInfo("synthetic camera", 64, 48, 30.0, True, True, 0.001)
    # Another process makes the directory between any look and the mkdir: nothing may rest on
    # a look (Path.exists says no, as it would have a moment earlier).
    monkeypatch.setattr(Path, "exists", lambda self: False)
    with (
        EpisodeRecorder(tmp_path, info, "expert") as first,
        EpisodeRecorder(tmp_path, info, "expert") as second,
    ):
        assert first.directory != second.directory
        assert first.directory.is_dir() and second.directory.is_dir()
    # In different directories too: merged into one dataset, they must not collide.
    with (
        EpisodeRecorder(tmp_path / "a", info, "expert") as first,
        EpisodeRecorder(tmp_path / "b", info, "expert") as second,
    ):
        assert first.directory.name != second.directory.name


def test_two_runs_unpacking_one_shard_at_once_both_get_it(tmp_path, monkeypatch):
    """The runs of a sweep share a dataset and its cache: a run that unpacks a shard while
    another is halfway through the same one must not pull the file from under it."""
    import threading

    import edge.data.loader as loader

    episode, _ = record_episode(tmp_path / "episodes", 20, seed=1)
    build_dataset([episode_recording(episode)], tmp_path / "dataset", downscale=2)
    first = SequenceDataset(tmp_path / "dataset", recordings=[0])
    second = SequenceDataset(tmp_path / "dataset", recordings=[0])
    save, interleaved = np.save, []

    def save_then_let_the_other_run_go(path, array):
        save(path, array)
        if not interleaved:  # the other run unpacks the whole shard between our save and rename
            interleaved.append(path)
            other = threading.Thread(target=second._unpack, args=(0,))
            other.start()
            other.join()

    monkeypatch.setattr(loader.np, "save", save_then_let_the_other_run_go)
    first._unpack(0)
    assert interleaved and first[0][0].shape == second[0][0].shape == (16, 4, 120, 212)
    assert not list((tmp_path / "dataset" / ".cache").glob("*partial*"))


def test_a_subset_keeps_the_recordings_that_drove_what_another_dataset_did(tmp_path, capsys):
    from edge.data.__main__ import main

    for seed in (1, 2, 3):
        record_episode(tmp_path / "all", 20, seed=seed)
    for seed in (3, 2):
        record_episode(tmp_path / "some", 20, seed=seed, steering_offset=0.5)
    for name in ("all", "some"):
        build = ["build", str(tmp_path / name), "--out", str(tmp_path / f"{name}-data"), "--downscale", "2"]
        assert main(build) == 0
    command = ["subset", str(tmp_path / "all-data"), "--like", str(tmp_path / "some-data")]
    assert main([*command, "--out", str(tmp_path / "same")]) == 0
    assert "2 recordings, 40 frames" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "same" / "manifest.json").read_text())
    like = [
        r["track"] for r in json.loads((tmp_path / "some-data" / "manifest.json").read_text())["recordings"]
    ]
    assert [r["track"] for r in manifest["recordings"]] == like  # the drives of "all", in the order of "some"
    assert sorted(like) == ["t2", "t3"]
    assert [r["index"] for r in manifest["recordings"]] == [0, 1]
    whole = json.loads((tmp_path / "all-data" / "manifest.json").read_text())
    for shard in manifest["shards"]:  # the very shards of "all", renumbered
        source = next(s for s in whole["shards"] if s["sha256"] == shard["sha256"])
        assert (tmp_path / "same" / shard["file"]).resolve() == (
            tmp_path / "all-data" / source["file"]
        ).resolve()
    windows = SequenceDataset(tmp_path / "same", [0, 1], 16)
    assert len(windows) > 0
    record_episode(tmp_path / "other", 20, seed=9)
    assert (
        main(["build", str(tmp_path / "other"), "--out", str(tmp_path / "other-data"), "--downscale", "2"])
        == 0
    )
    assert main([*command[:2], "--like", str(tmp_path / "other-data"), "--out", str(tmp_path / "x")]) == 1
    assert "none of its recordings drove" in capsys.readouterr().err
