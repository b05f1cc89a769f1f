"""edge-train on a tiny simulator dataset: the loss falls, resume continues where it stopped,
early stopping triggers, the best checkpoint exports, and bad input is refused plainly."""

from __future__ import annotations

import itertools
import json

import pytest

pytest.importorskip("pybullet")

from edge.models.checkpoint import load_checkpoint  # noqa: E402
from edge.train.trainer import TrainingError, TrainSettings, train  # noqa: E402

# 128×96 camera, 2× downscale → 64×48 model input (padded convolutions fit it).
TINY = dict(architecture="early-lstm", padded=True, epochs=3, patience=3, learning_rate=3e-3)


def test_validation_loss_falls_and_the_best_checkpoint_exports(tiny_dataset, tmp_path):
    from export.onnx_export import export_checkpoint

    result = train(tiny_dataset, tmp_path / "run", TrainSettings(**TINY), progress=False)
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [row["epoch"] for row in history] == [1, 2, 3]
    assert result.best_val_loss < history[0]["val_loss"]
    checkpoint = load_checkpoint(result.best_checkpoint)
    facts = checkpoint.facts
    assert facts["frame_spec"]["raw_width"] == 128 and facts["frame_spec"]["downscale"] == 2
    assert facts["epoch"] == result.best_epoch and facts["test_loss"] == pytest.approx(result.test_loss)
    assert sorted(facts["split"]["train"] + facts["split"]["val"] + facts["split"]["test"]) == [0, 1, 2, 3]
    assert (checkpoint.model.config.input_height, checkpoint.model.config.input_width) == (48, 64)
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    report = export_checkpoint(result.best_checkpoint, tmp_path / "model.onnx", parity_steps=4)
    assert report.ok and report.steps == 4
    # The speed the drives went at travels dataset → checkpoint → model file → edge-run --sim.
    from edge.sim.expert import TRAINING_DUTY
    from runtime.cli import trained_duty
    from runtime.config import load_config

    assert facts["duty"] == TRAINING_DUTY != load_config().speed.duty
    assert trained_duty(load_config(None, {"model.path": str(tmp_path / "model.onnx")})) == TRAINING_DUTY
    # So does the steering range of the car that drove (its servo calibration), not export's ±0.4.
    from edge.metadata import read_metadata
    from runtime.config import SteeringSettings

    car = SteeringSettings().limits_rad
    assert facts["steering_limits_rad"] == list(car)
    assert read_metadata(tmp_path / "model.onnx").steering_limits_rad == pytest.approx(car)
    from edge.train.plot import main as plot

    assert plot([str(tmp_path / "run"), "--out", str(tmp_path / "curves.png")]) == 0
    assert (tmp_path / "curves.png").stat().st_size > 5000


def test_resume_continues_from_the_saved_epoch_as_if_never_stopped(tiny_dataset, tmp_path):
    whole = train(tiny_dataset, tmp_path / "whole", TrainSettings(**TINY), progress=False)
    train(tiny_dataset, tmp_path / "parts", TrainSettings(**{**TINY, "epochs": 2}), progress=False)
    with pytest.raises(TrainingError, match="already holds a run; pass --resume"):
        train(tiny_dataset, tmp_path / "parts", TrainSettings(**TINY), progress=False)
    resumed = train(tiny_dataset, tmp_path / "parts", TrainSettings(**TINY), resume=True, progress=False)
    rows = json.loads((tmp_path / "parts" / "history.json").read_text())
    reference = json.loads((tmp_path / "whole" / "history.json").read_text())
    assert [row["epoch"] for row in rows] == [1, 2, 3]
    assert [row["val_loss"] for row in rows] == pytest.approx(
        [row["val_loss"] for row in reference], rel=1e-4
    )
    assert resumed.best_val_loss == pytest.approx(whole.best_val_loss, rel=1e-4)


def test_early_stopping_after_patience_epochs_without_improvement(tiny_dataset, tmp_path):
    # A zero learning rate never improves on the first epoch's validation loss.
    settings = TrainSettings(**{**TINY, "learning_rate": 0.0, "epochs": 10, "patience": 2})
    result = train(tiny_dataset, tmp_path / "run", settings, progress=False)
    assert result.stopped_early and result.epochs_run == 3 and result.best_epoch == 1


def test_bad_input_is_refused_with_what_to_do(tiny_dataset, tmp_path, capsys):
    from edge.train.__main__ import main

    with pytest.raises(TrainingError, match="nothing to resume"):
        train(tiny_dataset, tmp_path / "new", TrainSettings(**TINY), resume=True, progress=False)
    assert main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")]) == 2
    assert "no manifest.json; build the dataset first" in capsys.readouterr().err
    # 64×48 frames are too small for the unpadded head: the config error says so.
    assert main([str(tiny_dataset), "--out", str(tmp_path / "run2")]) == 2
    assert "too small" in capsys.readouterr().err


def test_sweep_writes_the_open_loop_table_and_skips_finished_cells(tiny_dataset, tmp_path, capsys):
    from edge.train.sweep import main

    argv = [str(tiny_dataset), "--out", str(tmp_path / "sweep"), "--archs", "early-lstm", "rgb-lstm"]
    argv += ["--seeds", "0", "1", "--padded", "--epochs", "1", "--lrs", "3e-3"]
    assert main(argv) == 0
    result = json.loads((tmp_path / "sweep" / "open-loop.json").read_text())
    assert len(result["runs"]) == 4 and set(result["table"]) == {"early-lstm", "rgb-lstm"}
    early = result["table"]["early-lstm"]
    tests = [1e3 * run["test_loss"] for run in result["runs"] if run["architecture"] == "early-lstm"]
    assert early["test_mse_e3_mean"] == pytest.approx(sum(tests) / 2) and early["test_mse_e3_std"] > 0
    assert early["paper_test_mse_e3"] == [7.53, 0.49]
    table = (tmp_path / "sweep" / "open-loop.md").read_text()
    assert "| EARLY-LSTM | 0.003 | none | yes | 2 |" in table and "7.53 ± 0.49" in table
    history = tmp_path / "sweep" / "early-lstm-lr0.003-s0-padded" / "history.json"
    before = history.stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 0  # every cell finished: nothing is trained again
    assert history.stat().st_mtime_ns == before


def test_an_interrupted_sweep_has_the_table_of_what_finished(tiny_dataset, tmp_path, monkeypatch):
    import edge.train.sweep as sweep

    real, calls = sweep.run_cell, []

    def interrupted_at_the_second(dataset, out, settings):
        calls.append(settings.architecture)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(dataset, out, settings)

    monkeypatch.setattr(sweep, "run_cell", interrupted_at_the_second)
    argv = [str(tiny_dataset), "--out", str(tmp_path / "sweep"), "--archs", "early-lstm", "rgb-lstm"]
    argv += ["--seeds", "0", "--padded", "--epochs", "1", "--lrs", "3e-3"]
    with pytest.raises(KeyboardInterrupt):
        sweep.main(argv)
    table = (tmp_path / "sweep" / "open-loop.md").read_text()
    assert table.startswith("1 of 2 runs finished (— : not yet; the same command continues the sweep).")
    assert "| EARLY-LSTM | 0.003 | none | yes | 1 |" in table
    assert "| RGB-LSTM | — | — | — | 0 | — | — | 9.57 ± 2.37 | 2 | — |" in table  # paper rank of 2
    assert json.loads((tmp_path / "sweep" / "open-loop.json").read_text())["expected_runs"] == 2
    # A run stopped before its first epoch ended (a directory without last.pt) starts afresh.
    (tmp_path / "sweep" / "rgb-lstm-lr0.003-s0-padded" / "tensorboard").mkdir(parents=True)
    monkeypatch.setattr(sweep, "run_cell", real)
    assert sweep.main(argv) == 0
    assert len(json.loads((tmp_path / "sweep" / "open-loop.json").read_text())["runs"]) == 2


def test_a_sweep_continues_from_its_published_table_where_its_runs_are_gone(tiny_dataset, tmp_path):
    import shutil

    from edge.train.sweep import main

    published = tmp_path / "results"
    argv = [str(tiny_dataset), "--out", str(tmp_path / "sweep"), "--seeds", "0", "--padded", "--epochs", "1"]
    argv += ["--lrs", "3e-3", "--max-val-windows", "2", "--publish", str(published)]
    assert main([*argv, "--archs", "early-lstm"]) == 0
    shutil.rmtree(tmp_path / "sweep")  # another machine: only the published table is there
    assert main([*argv, "--archs", "early-lstm", "rgb-lstm"]) == 0
    assert not (tmp_path / "sweep" / "early-lstm-lr0.003-s0-padded").exists()  # not trained again
    runs = json.loads((published / "open-loop.json").read_text())["runs"]
    assert [run["architecture"] for run in runs] == ["early-lstm", "rgb-lstm"]
    assert all(run["max_val_windows"] == 2 for run in runs)
    # Other settings are other cells: a published run of a different budget is not kept.
    shutil.rmtree(tmp_path / "sweep")
    assert main([*argv[:-4], "--archs", "early-lstm", "--publish", str(published)]) == 0
    assert (tmp_path / "sweep" / "early-lstm-lr0.003-s0-padded").exists()


def test_sweep_cells_run_as_ray_tasks(tiny_dataset, tmp_path):
    pytest.importorskip("ray")
    from edge.train.sweep import main

    argv = [str(tiny_dataset), "--out", str(tmp_path / "sweep"), "--archs", "early-lstm", "--seeds", "0", "1"]
    argv += ["--padded", "--epochs", "1", "--lrs", "3e-3", "--ray", "local"]
    assert main(argv) == 0
    runs = json.loads((tmp_path / "sweep" / "open-loop.json").read_text())["runs"]
    assert sorted(run["seed"] for run in runs) == [0, 1]
    assert all(
        (tmp_path / "sweep" / f"early-lstm-lr0.003-s{seed}-padded" / "best.pt").exists() for seed in (0, 1)
    )


def test_the_authors_fidelity_preset_reaches_the_trained_model(tiny_dataset, tmp_path):
    from edge.models.config import AUTHORS_WIRING_SEED

    settings = dict(TINY, architecture="dcn-cfc", epochs=1, max_train_windows=2)
    ours = train(tiny_dataset, tmp_path / "paper", TrainSettings(**settings), progress=False)
    theirs = train(
        tiny_dataset, tmp_path / "authors", TrainSettings(**settings, fidelity="authors"), progress=False
    )
    paper, authors = (load_checkpoint(r.best_checkpoint).model.config for r in (ours, theirs))
    assert (paper.dcn_offset_relu, authors.dcn_offset_relu) == (False, True)
    assert authors.wiring_seed == AUTHORS_WIRING_SEED != paper.wiring_seed
    assert (paper.zacn_offsets, authors.zacn_offsets) == ("paper", "authors")
    assert (paper.authors_init, authors.authors_init) == (paper.zscore_unbiased, authors.zscore_unbiased) == (
        False, True
    )  # fmt: skip
    aligned = train(
        tiny_dataset, tmp_path / "aligned", TrainSettings(**settings, zacn_offsets="aligned"), progress=False
    )
    assert load_checkpoint(aligned.best_checkpoint).model.config.zacn_offsets == "aligned"


def test_the_sweep_searches_the_setting_with_the_best_validation_loss(tiny_dataset, tmp_path):
    from edge.train.sweep import main

    argv = [str(tiny_dataset), "--out", str(tmp_path / "sweep"), "--archs", "early-lstm", "--padded"]
    argv += ["--seeds", "0", "1", "--epochs", "1", "--max-train-windows", "2", "--lrs", "3e-3"]
    argv += ["--normalizations", "none", "zscore", "--split-per-seed"]
    assert main(argv) == 0
    result = json.loads((tmp_path / "sweep" / "open-loop.json").read_text())
    runs = result["runs"]
    assert [(run["normalization"], run["seed"], run["split_seed"]) for run in runs] == [
        ("none", 0, 0), ("none", 1, 1), ("zscore", 0, 0), ("zscore", 1, 1)
    ]  # fmt: skip
    mean_val = {
        n: sum(r["val_loss"] for r in runs if r["normalization"] == n) / 2 for n in ("none", "zscore")
    }
    assert result["table"]["early-lstm"]["normalization"] == min(mean_val, key=mean_val.get)


def test_the_papers_protocol_is_72_runs_per_architecture_with_a_split_per_seed():
    from edge.models.config import NORMALIZATIONS
    from edge.train.sweep import PAPER_LEARNING_RATES, grid

    cells = grid(
        TrainSettings(), ["early-lstm"], [0, 1, 2], PAPER_LEARNING_RATES, NORMALIZATIONS, (False, True), True
    )
    assert len(cells) == 72 and len(set(cells)) == 72
    assert all(cell.split_seed == cell.seed for cell in cells)
    assert {cell.learning_rate for cell in cells} == {1e-3, 1e-4, 1e-5}


def test_the_authors_fidelity_trains_with_their_defaults_in_order_and_tests_the_last_epoch(
    tiny_dataset, tmp_path
):
    import argparse

    from edge.train.__main__ import add_training_options, settings_from

    parser = argparse.ArgumentParser()
    add_training_options(parser)
    theirs = settings_from(parser.parse_args(["--fidelity", "authors"]), "early-lstm", None, None)
    assert (theirs.learning_rate, theirs.seed) == (5e-4, 20250703)
    ours = settings_from(parser.parse_args([]), "early-lstm", None, None)
    assert (ours.learning_rate, ours.seed) == (1e-3, 0)
    given = settings_from(parser.parse_args(["--fidelity", "authors", "--lr", "1e-4"]), "early-lstm", 3, 1e-4)
    assert (given.learning_rate, given.seed) == (1e-4, 3)  # what is given wins

    from edge.data.loader import SequenceDataset

    seen, original = [], SequenceDataset.__getitem__

    def recording(self, index):
        seen.append((id(self), index))
        return original(self, index)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SequenceDataset, "__getitem__", recording)
        result = train(
            tiny_dataset,
            tmp_path / "authors",
            TrainSettings(**dict(TINY, epochs=2), fidelity="authors"),
            progress=False,
        )
    training = seen[0][0]  # the first windows read are the training set's, in epoch 1
    first_epoch = [index for _, index in itertools.takewhile(lambda read: read[0] == training, seen)]
    assert len(first_epoch) > 3 and first_epoch == sorted(first_epoch)  # in order, not shuffled
    assert result.tested_checkpoint.name == "final.pt"
    final = load_checkpoint(result.tested_checkpoint)
    assert final.facts["epoch"] == result.epochs_run and final.facts["test_loss"] == pytest.approx(
        result.test_loss
    )


def test_validation_on_a_subset_takes_the_same_evenly_spread_windows_every_time():
    import torch

    from edge.train.trainer import _validation_loader

    windows = list(range(100))
    loader = _validation_loader(windows, TrainSettings(max_val_windows=5), torch.device("cpu"))
    assert list(loader.dataset) == [0, 25, 50, 74, 99]
    assert len(_validation_loader(windows, TrainSettings(), torch.device("cpu")).dataset) == 100


def test_the_table_says_how_its_order_agrees_with_the_papers():
    from edge.train.sweep import PAPER_OPEN_LOOP, rank_agreement

    archs = ["rgb-lstm", "early-lstm", "late-lstm", "late-lrc"]  # the paper's MSE: 9.57, 7.53, 5.93, 7.80
    same = {a: {"test_mse_e3_mean": PAPER_OPEN_LOOP[a][0]} for a in archs}
    reversed_ = {a: {"test_mse_e3_mean": -PAPER_OPEN_LOOP[a][0]} for a in archs}
    assert rank_agreement(same) == (
        "Rank agreement with the paper over the 4 architectures run: Spearman ρ = 1.00; the 1 RGB-only "
        "models' mean rank among them: 4.0 here, 4.0 there."
    )
    assert "Spearman ρ = -1.00; the 1 RGB-only models' mean rank among them: 1.0 here, 4.0 there" in (
        rank_agreement(reversed_)
    )


def test_carried_state_epochs_walk_lanes_of_consecutive_windows_zeroed_between_recordings(tiny_dataset):
    import torch

    from edge.data.loader import SequenceDataset, read_manifest
    from edge.train.trainer import _evaluation_lanes, lanes

    recordings = [r["index"] for r in read_manifest(tiny_dataset)["recordings"]]
    windows = SequenceDataset(tiny_dataset, recordings, 16, with_depth=False)
    follows = windows.follows()
    shard_of = [shard for shard, _ in windows.windows]
    recording_of = [windows.shards[shard]["recording"] for shard in shard_of]
    # A window follows the one before it exactly when it is the same recording's next 16 frames.
    assert follows[0] is False and sum(follows) == len(follows) - len(recordings)
    for index in range(1, len(follows)):
        assert follows[index] == (recording_of[index] == recording_of[index - 1])
    starts = torch.randint(len(follows), (3,), generator=torch.Generator().manual_seed(0)).tolist()
    order, carried = lanes(follows, starts, 40)
    assert len(order) == 3 * 40 and carried[0] == [False] * 3
    for step in range(1, 40):
        for lane in range(3):
            before, now = order[(step - 1) * 3 + lane], order[step * 3 + lane]
            assert now == (before + 1) % len(follows)  # each lane goes on with the next window
            assert carried[step][lane] == follows[now]  # and carries its state unless it starts anew
    assert not all(map(all, carried[1:]))  # 40 steps over these recordings cross into another
    # Validation and test: lanes over stretches of their own, the windows in order, each once.
    loader, carried = _evaluation_lanes(windows, TrainSettings(batch_size=3), torch.device("cpu"))
    stretch = len(windows) // 3
    assert sorted(loader.dataset.indices) == list(range(3 * stretch))
    assert loader.dataset.indices[:3] == [0, stretch, 2 * stretch] and len(carried) == stretch


def test_a_carried_state_training_steps_from_the_last_windows_state_detached(tiny_dataset, tmp_path):
    import torch

    from edge.models.policy import Policy

    states, original = [], Policy.forward

    def spy(self, frames, state=None):
        states.append(state)
        predicted, after = original(self, frames, state)
        states.append(after)
        return predicted, after

    settings = TrainSettings(**dict(TINY, epochs=1), carry_state=True, batch_size=4, max_train_windows=40)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Policy, "forward", spy)
        train(tiny_dataset, tmp_path / "carried", settings, progress=False)
    steps = 40 // 4
    given, after = states[0 : 2 * steps : 2], states[1 : 2 * steps : 2]  # the training steps
    assert given[0] is None
    for before, now in zip(after[:-1], given[1:], strict=True):
        (h_before, c_before), (h_now, c_now) = before, now
        assert not h_now.requires_grad  # truncated: the gradient stops at the window's start
        carried = (h_now != 0).any(dim=1)
        assert carried.any()
        assert torch.equal(h_now[carried], h_before[carried].detach())
        assert torch.equal(c_now[carried], c_before[carried].detach())
        assert (c_now[~carried] == 0).all()
    # Validation and test carry it too: the model is chosen and tested as the car drives it.
    assert sum(state is not None for state in states[2 * steps :: 2]) > 1


def test_a_run_saved_before_a_setting_existed_resumes_with_its_default(tiny_dataset, tmp_path):
    import torch

    train(tiny_dataset, tmp_path / "run", TrainSettings(**{**TINY, "epochs": 1}), progress=False)
    saved = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    del saved["settings"]["carry_state"]  # as runs trained before it was added
    torch.save(saved, tmp_path / "run" / "last.pt")
    resumed = train(tiny_dataset, tmp_path / "run", TrainSettings(**TINY), resume=True, progress=False)
    assert resumed.epochs_run == 3
    with pytest.raises(TrainingError, match="other settings"):
        train(
            tiny_dataset,
            tmp_path / "run",
            TrainSettings(**TINY, carry_state=True),
            resume=True,
            progress=False,
        )


def test_a_run_started_from_a_checkpoint_has_its_weights_and_refuses_another_model(tiny_dataset, tmp_path):
    source = train(tiny_dataset, tmp_path / "source", TrainSettings(**{**TINY, "epochs": 2}), progress=False)
    start = str(source.best_checkpoint)
    # No learning: the started run's model is the checkpoint's, so it validates the same.
    unmoved = TrainSettings(**{**TINY, "epochs": 1, "learning_rate": 0.0}, init_from=start)
    result = train(tiny_dataset, tmp_path / "unmoved", unmoved, progress=False)
    assert result.best_val_loss == pytest.approx(source.best_val_loss, rel=1e-5)
    fresh = train(
        tiny_dataset, tmp_path / "fresh", TrainSettings(**{**TINY, "epochs": 1, "learning_rate": 0.0})
    )
    assert fresh.best_val_loss != pytest.approx(source.best_val_loss, rel=1e-3)
    other = TrainSettings(**{**TINY, "architecture": "rgb-lstm"}, init_from=start)
    with pytest.raises(TrainingError, match="is not the one this run trains"):
        train(tiny_dataset, tmp_path / "other", other, progress=False)
    with pytest.raises(TrainingError, match="--init-from: .*no such checkpoint"):
        train(
            tiny_dataset,
            tmp_path / "gone",
            TrainSettings(**TINY, init_from=str(tmp_path / "no.pt")),
            progress=False,
        )


def test_the_open_loop_table_says_how_many_runs_only_predict_the_mean_and_how_sure_its_rho_is():
    from edge.train.sweep import PAPER_OPEN_LOOP, rank_agreement

    archs = ["rgb-lstm", "early-lstm", "late-lstm", "late-lrc", "dcn-lstm"]
    table = {a: {"test_mse_e3_mean": PAPER_OPEN_LOOP[a][0], "seeds": [0, 1]} for a in archs}
    runs = [
        {
            "architecture": a,
            "seed": s,
            "test_loss": (9.3 if a == "rgb-lstm" else 5.0) * 1e-3,
            "label_variance": 9.3e-3,
        }
        for a in archs
        for s in (0, 1)
    ]
    said = rank_agreement(table, runs)
    assert "Spearman ρ = 1.00" in said and "2 of 10 runs only predict their test labels' mean" in said
    assert (
        "ρ lies within" in said and "among the 4 architectures whose seeds mostly learnt it is 1.00" in said
    )
    assert "only predict" not in rank_agreement(table, [])  # runs that do not know their labels' variance
