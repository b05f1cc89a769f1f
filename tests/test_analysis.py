"""VisualBackProp, SSIM noise robustness and steering smoothness."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from edge.analysis.visualbackprop import backprop_mask, trace_stack, visual_backprop
from edge.camera import D435I_NOMINAL
from edge.models import build_model
from edge.models.extractors import ConvStack


def test_visual_backprop_of_a_two_layer_net_is_the_mask_computed_by_hand():
    # 4×4 input → conv 2×2 stride 2 (→ 2×2) → conv 2×2 stride 1 (→ 1×1), ReLU after each.
    stack = ConvStack(1, ((1, 2, 2), (1, 2, 1)), (4, 4), padded=False)
    first, second = stack.layers[0], stack.layers[2]
    with torch.no_grad():
        first.weight.copy_(torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]]))  # picks the top-left pixel
        first.bias.zero_()
        second.weight.fill_(1.0)
        second.bias.fill_(-1.0)
    image = torch.tensor([[1.0, 9, 2, 9], [9, 9, 9, 9], [3, 9, 0, 9], [9, 9, 9, 9]])
    _, stages = trace_stack(stack, image[None, None])
    mask = backprop_mask(stages)[0]
    # Layer 1 maps: [[1, 2], [3, 0]]; layer 2: relu(1 + 2 + 3 + 0 - 1) = 5.
    # Back through layer 2 (ones 2×2, stride 1): 5 everywhere on 2×2, times layer 1's map:
    # [[5, 10], [15, 0]]; back through layer 1 (ones 2×2, stride 2): each value fills its
    # 2×2 block; normalized by the maximum 15.
    expected = np.kron(np.array([[5.0, 10.0], [15.0, 0.0]]), np.ones((2, 2))) / 15.0
    assert mask.numpy() == pytest.approx(expected)


def test_padded_layers_map_back_to_the_input_size():
    stack = ConvStack(1, ((2, 3, 2), (2, 3, 1)), (9, 10), padded=True)
    with torch.no_grad():
        for parameter in stack.parameters():
            parameter.abs_()  # no dead ReLU: a mask that is not all zeros
    _, stages = trace_stack(stack, torch.rand(2, 1, 9, 10))
    mask = backprop_mask(stages)
    assert mask.shape == (2, 9, 10) and float(mask.min()) == 0.0 and float(mask.max()) == 1.0


@pytest.mark.parametrize("extractor", ["rgb", "early", "late", "dcn", "zacn"])
def test_every_extractor_gets_masks_of_the_frame_size(extractor):
    torch.manual_seed(0)
    model = build_model(f"{extractor}-lstm", intrinsics=D435I_NOMINAL).eval()
    frames = torch.rand(2, model.config.in_channels, 120, 212)
    if model.config.uses_depth:
        frames[:, 3] = 0.5 + 3 * frames[:, 3]
    masks = visual_backprop(model, frames)
    expected = {"rgb": ["frame"], "early": ["frame"], "late": ["rgb", "depth"]}.get(extractor, ["rgb"])
    assert sorted(masks) == sorted(expected)
    for mask in masks.values():
        assert mask.shape == (2, 120, 212) and 0.0 <= float(mask.min()) and float(mask.max()) == 1.0


def test_the_deformable_layer_moves_the_mask_with_its_offsets():
    torch.manual_seed(1)
    model = build_model("zacn-lstm", intrinsics=D435I_NOMINAL).eval()
    flat = torch.rand(1, 4, 120, 212)
    flat[:, 3] = 2.0  # constant depth: ZACN offsets are exactly zero
    tilted = flat.clone()
    tilted[:, 3] = torch.linspace(0.5, 4.0, 120)[:, None]  # a floor: non-zero offsets
    plain, shifted = visual_backprop(model, flat)["rgb"], visual_backprop(model, tilted)["rgb"]
    assert float((plain - shifted).abs().max()) > 1e-3


def test_ssim_of_identical_maps_is_one_and_of_unrelated_maps_is_low():
    from edge.analysis.robustness import ssim

    rng = np.random.default_rng(0)
    first, second = rng.random((60, 106)), rng.random((60, 106))
    assert ssim(first, first) == pytest.approx(1.0)
    assert ssim(first, second) < 0.1


def test_attention_ssim_falls_as_the_noise_grows():
    from edge.analysis.robustness import attention_ssim

    torch.manual_seed(0)
    model = build_model("early-lstm").eval()
    frames = torch.rand(4, 4, 120, 212) * 0.2 + 0.4
    frames[:, 3] = 2.0
    result = attention_ssim(model, frames, variances=(0.0, 0.3))
    assert result[0.0]["frame"] == pytest.approx([1.0] * 4)
    assert max(result[0.3]["frame"]) < 0.99


def test_smoothness_counts_consecutive_changes_and_plots(tmp_path):
    from edge.analysis.smoothness import plot_histograms, steering_changes, summary

    changes = steering_changes(np.array([0.0, 0.1, np.nan, 0.05, 0.05]))
    assert changes == pytest.approx([0.1, 0.05, 0.0])
    assert summary(changes)["max_rad"] == pytest.approx(0.1)
    path = plot_histograms(
        {"model": np.sin(np.arange(100) / 10), "expert": np.zeros(100)}, tmp_path / "s.png"
    )
    assert path.stat().st_size > 1000


def test_the_analysis_commands_write_overlays_tables_and_plots(tmp_path, exported_model, capsys):
    from edge.analysis.__main__ import main
    from edge.models.checkpoint import save_checkpoint
    from tests.support import record_episode

    checkpoint = exported_model.with_suffix(".pt")  # its checkpoint, frames 424×240 ÷ 2
    facts = {"frame_spec": {"raw_width": 424, "raw_height": 240, "downscale": 2}}
    rgb_checkpoint = save_checkpoint(tmp_path / "rgb-lstm.pt", build_model("rgb-lstm"), facts)
    episode, _ = record_episode(tmp_path / "episodes", 20, seed=1)
    out = tmp_path / "attention"
    assert (
        main(
            [
                "attention",
                str(checkpoint),
                "--frames",
                str(episode),
                "--out",
                str(out),
                "--count",
                "3",
                "--every",
                "2",
                "--mp4",
            ]
        )
        == 0
    )
    assert len(list(out.glob("attention-*.png"))) == 3 and (out / "attention.mp4").stat().st_size > 0
    assert (
        main(
            [
                "noise",
                str(checkpoint),
                str(rgb_checkpoint),
                "--frames",
                str(episode),
                "--out",
                str(tmp_path / "noise"),
                "--count",
                "2",
            ]
        )
        == 0
    )
    table = (tmp_path / "noise" / "noise.md").read_text()
    assert "| EARLY-LSTM | frame |" in table and "| RGB-LSTM | frame |" in table  # RGB: no depth fed
    assert (tmp_path / "noise" / "noise.png").exists()
    plot = tmp_path / "smooth.png"
    assert main(["smoothness", str(episode), "--posthoc", str(exported_model), "--out", str(plot)]) == 0
    printed = capsys.readouterr().out
    assert "(recorded): 20 commands" in printed and "every frame): 20 commands" in printed and plot.exists()
    assert main(["attention", str(checkpoint), "--frames", str(tmp_path), "--out", str(out)]) == 2
    assert "not a dataset, an episode or a RealSense recording" in capsys.readouterr().err


def test_double_grouping_picks_the_best_cores_per_extractor_and_extractors_per_core():
    from edge.analysis.study import select_models

    scores = {"early-lstm": 1, "early-cfc": 2, "early-ltc": 3, "rgb-lstm": 4, "rgb-cfc": 6, "rgb-ltc": 5}
    table = {name: {"test_mse_e3_mean": value} for name, value in scores.items()}
    # Best core of each extractor: early-lstm, rgb-lstm; best extractor of each core: early-*.
    assert select_models(table, per_group=1) == ["early-lstm", "early-cfc", "early-ltc", "rgb-lstm"]
    assert len(select_models(table, per_group=2)) == 6


def test_the_drops_curve_needs_three_rates_of_one_model(tmp_path):
    from edge.analysis.study_report import Run, drops_curve

    def run(condition, laps, track="test-hall"):
        return Run("m", condition, track, laps, False, None, [], 0.0, None, None, "p.png", 5.0)

    assert drops_curve([run("clean", 5.0), run("drops (23 of 30 fps)", 5.0)], tmp_path) is None
    elsewhere = run("drops (10 of 30 fps), unseen layout 1", 5.0, "gen-test-1")  # not on the curve
    assert drops_curve([run("clean", 5.0), run("drops (23 of 30 fps)", 5.0), elsewhere], tmp_path) is None
    runs = [run("clean", 5.0), run("drops (23 of 30 fps)", 3.0), run("drops (10 of 30 fps)", 0.2)]
    assert drops_curve(runs + [run("noise 0.1", 1.0)], tmp_path) == tmp_path / "drops-curve.png"
    assert (tmp_path / "drops-curve.png").stat().st_size > 1000


def test_the_closed_loop_report_builds_on_a_tiny_configuration(tmp_path):
    pytest.importorskip("pybullet")
    from edge.analysis.__main__ import main
    from edge.baselines.tinylidarnet import TinyLidarNet, export_tinylidarnet
    from edge.models.checkpoint import save_checkpoint
    from edge.preprocess import FrameSpec

    torch.manual_seed(0)
    spec = FrameSpec(raw_width=128, raw_height=96, downscale=2)
    model = build_model("early-lstm", padded=True, input_height=48, input_width=64)
    checkpoint = save_checkpoint(tmp_path / "tiny.pt", model, facts={"frame_spec": spec.to_dict()})
    lidar = export_tinylidarnet(TinyLidarNet().eval(), tmp_path / "lidar.onnx")
    out = tmp_path / "study"
    argv = [str(checkpoint), "--out", str(out), "--laps", "0.01", "--lidar", str(lidar)]
    conditions = [
        "clean", "noise 0.1", "drops (23 of 30 fps)", "drops (10 of 30 fps)", "out of distribution", "carpet",
        "noise 0.1, unseen layout 2", "delay 66 ms", "ood layout 1",  # any condition: the delays, the family
    ]  # fmt: skip
    assert main(["closed-loop", *argv, "--conditions", *conditions]) == 0
    report = (out / "report.md").read_text()
    assert "| condition | tiny | tinylidarnet |" in report
    assert all(f"| {condition} |" in report for condition in conditions)
    assert (out / "table.md").read_text().splitlines()[0] == "| condition | tiny | tinylidarnet |"
    assert json.loads((out / "tracks" / "test-hall-carpet.json").read_text())["hall"]["floor"] == "carpet"
    assert (out / "tiny-clean.png").exists() and (out / "tinylidarnet-out-of-distribution.png").exists()
    assert (out / "attention-tiny.png").exists()  # by the model's name, not its architecture
    assert (out / "drops-curve.png").exists() and "![drops curve](drops-curve.png)" in report
    runs = json.loads((out / "study.json").read_text())
    assert {(r["model"], r["condition"]) for r in runs} == {
        *(("tiny", condition) for condition in conditions),
        ("tinylidarnet", "clean"), ("tinylidarnet", "out of distribution"),
    }  # fmt: skip
    assert list(out.glob("*.onnx")) == [out / "tiny.onnx"]  # the noisy copy is the simulator's, gone
    assert "11 of 11 drives finished; " in report and all(r["wall_s"] > 0 for r in runs)
    before = (out / "tiny-clean.png").stat().st_mtime_ns
    assert main(["closed-loop", *argv, "--conditions", *conditions]) == 0
    assert (out / "tiny-clean.png").stat().st_mtime_ns == before  # finished runs are not driven again
    assert main(["closed-loop", "--out", str(out), "--sweep", str(tmp_path)]) == 2
    # Interrupted at its first drive: the report is of what has finished, and says what has not.
    import edge.analysis.study as study_module

    (out / "tiny-noise-0-1.png").unlink()

    def interrupted(*job):
        raise study_module.StudyError("stopped by a signal")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(study_module, "drive_row", interrupted)
        assert main(["closed-loop", *argv, "--conditions", *conditions]) != 0
    report = (out / "report.md").read_text()
    assert "10 of 11 drives finished (— : not yet driven; the same command continues the study)" in report
    assert "| noise 0.1 | — | — |" in report and "| clean | " in report and "| clean | — |" not in report


def test_the_car_is_tracked_in_an_overhead_video_where_the_true_path_is_known(tmp_path, capsys):
    pytest.importorskip("pybullet")
    import cv2

    from edge.analysis.__main__ import main
    from edge.sim.camera_model import CameraModel
    from edge.sim.progress import start_state
    from edge.sim.track import Track
    from edge.sim.world import World

    track = Track.load("test-hall")
    truth = [start_state(track, s) for s in np.linspace(0.0, 30.0, 40)]  # 40 frames along the lap
    video = tmp_path / "overhead.mp4"
    with World(track, CameraModel(width=64, height=48)) as world:
        writer = None
        for state in truth:
            image, to_pixel = world.overhead(state)
            if writer is None:
                writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, image.shape[1::-1])
            writer.write(image[..., ::-1])
        writer.release()
    corners = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 9.0], [0.0, 9.0]])  # known floor points
    calibration = tmp_path / "calibration.json"
    calibration.write_text(json.dumps({"pixels": to_pixel(corners).tolist(), "world_m": corners.tolist()}))
    out = tmp_path / "tracked"
    argv = [
        "overhead",
        str(video),
        "--calibration",
        str(calibration),
        "--out",
        str(out),
        "--track",
        "test-hall",
    ]
    assert main(argv) == 0
    assert "car found in 40 of 40 frames" in capsys.readouterr().out
    rows = np.loadtxt(out / "path.csv", delimiter=",", skiprows=1)
    error = np.hypot(rows[:, 3] - [s.x for s in truth], rows[:, 4] - [s.y for s in truth])
    assert error.mean() < 0.05 and error.max() < 0.12  # metres; the hall is 19 m across 640 px
    assert (out / "path-over-video.png").exists() and (out / "path-over-track.png").exists()
    calibration.write_text("{}")
    assert main(argv) == 2 and "not a calibration file" in capsys.readouterr().err


def _earlier_run(out: Path, models: tuple[str, ...], **fields) -> None:
    """study.json and the figures of an earlier run: each model passed test-hall clean."""
    import dataclasses

    from edge.analysis.study_report import Run

    out.mkdir()
    earlier = []
    for model in models:
        (out / f"{model}-clean.png").write_bytes(b"png")
        earlier.append(Run(model, "clean", "test-hall", 5.0, False, None, [50.0] * 5, 0.01, 4.0, 6.0,
                           f"{model}-clean.png", 5.0, **fields))  # fmt: skip
    (out / "study.json").write_text(json.dumps([dataclasses.asdict(run) for run in earlier]))


def test_a_study_extended_by_a_model_keeps_the_rows_of_the_models_studied_before(tmp_path, monkeypatch):
    """The models of an earlier run need not be at hand: their rows, figures and columns stay
    in the report, and only the new model is driven (again only if its weights changed)."""
    import edge.analysis.study as study_module
    from edge.analysis.study_report import Run

    out = tmp_path / "study"
    _earlier_run(out, ("old", "tinylidarnet"))
    (out / "attention-old.png").write_bytes(b"png")
    driven = []

    def drive(onnx, name, condition, where, laps, duty, overrides, out):
        driven.append((name, condition))
        (out / "new-clean.png").write_bytes(b"png")
        return Run(name, condition, "test-hall", 1.0, True, 0.3, [], 0.02, 4.0, 6.0, "new-clean.png", laps)

    monkeypatch.setattr(study_module, "study_models", lambda checkpoints, out, _: [("new", out / "new.onnx")])
    monkeypatch.setattr(study_module, "weights_sha", lambda path: f"sha of {path.name}")
    monkeypatch.setattr(study_module, "attention_figure", lambda _, out, name: out / f"attention-{name}.png")
    monkeypatch.setattr(study_module, "drive_row", drive)
    clean = [condition for condition in study_module.CONDITIONS if condition[0] == "clean"]
    study_module.run_study([tmp_path / "new.pt"], out, laps=5.0, conditions=clean)
    assert driven == [("new", "clean")]
    assert (out / "table.md").read_text().splitlines()[0] == "| condition | old | new | tinylidarnet |"
    rows = {(row["model"], row["condition"]) for row in json.loads((out / "study.json").read_text())}
    assert rows == {("old", "clean"), ("new", "clean"), ("tinylidarnet", "clean")}
    report = (out / "report.md").read_text()
    assert "3 of 3 drives finished" in report and "(attention-old.png)" in report
    # Continued with the same weights: nothing is driven again; with other weights, the new
    # model's rows are driven again and the others' kept.
    study_module.run_study([tmp_path / "new.pt"], out, laps=5.0, conditions=clean)
    assert driven == [("new", "clean")]
    monkeypatch.setattr(study_module, "weights_sha", lambda path: "retrained, other weights")
    study_module.run_study([tmp_path / "new.pt"], out, laps=5.0, conditions=clean)
    assert driven == [("new", "clean")] * 2
    rows = json.loads((out / "study.json").read_text())
    assert {row["model"]: row["weights"] for row in rows} == {
        "old": None, "new": "retrained, other weights", "tinylidarnet": None
    }  # fmt: skip


def test_a_model_driven_again_keeps_its_column(tmp_path, monkeypatch):
    """Retrained (other weights), the first model of a study is driven again and stays first,
    in the table and in study.json, for the run after."""
    import edge.analysis.study as study_module
    from edge.analysis.study_report import Run

    out = tmp_path / "study"
    _earlier_run(out, ("first", "second"), weights="old")

    def drive(onnx, name, condition, where, laps, duty, overrides, out):
        return Run(name, condition, "test-hall", 5.0, False, None, [49.0] * 5, 0.01, 4.0, 6.0,
                   f"{name}-clean.png", laps)  # fmt: skip

    models = lambda checkpoints, out, _: [("first", out / "first.onnx")]  # noqa: E731
    monkeypatch.setattr(study_module, "study_models", models)
    monkeypatch.setattr(study_module, "weights_sha", lambda path: "new")
    monkeypatch.setattr(study_module, "attention_figure", lambda _, out, name: out / f"attention-{name}.png")
    monkeypatch.setattr(study_module, "drive_row", drive)
    clean = [condition for condition in study_module.CONDITIONS if condition[0] == "clean"]
    study_module.run_study([tmp_path / "first.pt"], out, laps=5.0, conditions=clean)
    assert (out / "table.md").read_text().splitlines()[0] == "| condition | first | second |"
    rows = json.loads((out / "study.json").read_text())
    assert [(row["model"], row["weights"], row["lap_times_s"][0]) for row in rows] == [
        ("first", "new", 49.0), ("second", "old", 50.0)
    ]  # fmt: skip


def test_a_study_model_kept_as_onnx_is_driven_as_it_is(tmp_path, monkeypatch):
    """A later run has the study's exported models (results/study/models), not the training
    runs: an .onnx given is driven without exporting, and its attention figure is kept."""
    import edge.analysis.study as study_module
    import export.onnx_export
    from edge.analysis.study_report import Run

    out, kept = tmp_path / "study", tmp_path / "models" / "kept.onnx"
    out.mkdir()
    kept.parent.mkdir()
    kept.write_bytes(b"onnx")
    (out / "attention-kept.png").write_bytes(b"png")
    driven = []

    def drive(onnx, name, condition, where, laps, duty, overrides, out):
        driven.append((onnx, name))
        (out / "kept-clean.png").write_bytes(b"png")
        return Run(name, condition, "test-hall", 5.0, False, None, [50.0] * 5, 0.01, 4.0, 6.0,
                   "kept-clean.png", laps)  # fmt: skip

    def never(*_):
        raise AssertionError("needs the training run")

    monkeypatch.setattr(export.onnx_export, "export_checkpoint", never)
    monkeypatch.setattr(study_module, "attention_figure", never)
    monkeypatch.setattr(study_module, "weights_sha", lambda path: "sha")
    monkeypatch.setattr(study_module, "drive_row", drive)
    clean = [condition for condition in study_module.CONDITIONS if condition[0] == "clean"]
    study_module.run_study([kept], out, laps=5.0, conditions=clean)
    assert driven == [(kept, "kept")]
    assert "(attention-kept.png)" in (out / "report.md").read_text()


def test_a_signal_to_the_study_ends_it_instead_of_counting_as_a_result(tmp_path, monkeypatch):
    """SIGTERM reaches the session, which stops the car and returns: a run cut short that way
    must not be kept as the model's result (and the study must not go on to the next run)."""
    pytest.importorskip("pybullet")
    import edge.sim.closed_loop
    from edge.analysis.study import StudyError, drive_model
    from runtime.loop import LoopResult

    def stopped_by_a_signal(config, *args, **kwargs):
        return edge.sim.closed_loop.SimOutcome(LoopResult(steps=5, reason="signal SIGTERM"), None)

    monkeypatch.setattr(edge.sim.closed_loop, "drive", stopped_by_a_signal)
    with pytest.raises(StudyError, match="signal SIGTERM"):
        drive_model(tmp_path / "m.onnx", "test-hall", 1.0, 0.09, {}, tmp_path / "m-clean.png")


def test_the_papers_outcomes_sit_beside_ours_where_it_reports_them():
    from edge.analysis.conditions import paper_outcome

    assert paper_outcome("rgb-lstm", "clean") == "paper: failed"
    assert paper_outcome("late-cfc", "drops (23 of 30 fps)") == "paper: passed"
    assert paper_outcome("early-lstm", "noise 0.3 unclipped") == "paper: passed"
    assert paper_outcome("late-cfc", "noise 0.1") == "paper: failed"
    assert paper_outcome("late-cfc", "noise 0.2") == ""  # it had already failed at 0.1
    assert paper_outcome("early-ltc", "clean") == ""  # not driven in the paper
    assert paper_outcome("early-lstm", "carpet") == ""
    assert paper_outcome("early-lstm", "noise 0.1, unseen layout 2") == ""  # the paper drove one track
    assert paper_outcome("rgb-lstm", "noise 0.1") == paper_outcome("rgb-cfc", "noise 0.1 unclipped") == ""


def test_the_papers_scale_puts_its_noise_and_drops_on_every_unseen_layout():
    from edge.analysis.conditions import CONDITIONS, DROPS_CURVE, on_unseen_layouts

    crossed = on_unseen_layouts(CONDITIONS + DROPS_CURVE)
    by_name = {name: (track, overrides) for name, track, overrides in crossed}
    assert by_name["noise 0.2, unseen layout 3"] == ("gen-test-3", {"sim.noise_variance": 0.2})
    assert by_name["drops (23 of 30 fps), unseen layout 1"] == ("gen-test-1", {"sim.delivered_fps": 23.0})
    assert len(crossed) == 3 * 4  # noise 0.1/0.2/0.3 and 23 of 30 fps on each of three layouts
    assert not any(name.startswith(("clean", "carpet", "out of")) or "unclipped" in name for name in by_name)
    assert not any(name.startswith("drops (10") for name in by_name)  # the drops curve: test-hall


def tiny_rgb_checkpoint(tmp_path):
    """An untrained RGB-LSTM for 128×96 frames: a study's drives in seconds."""
    from edge.models.checkpoint import save_checkpoint
    from edge.preprocess import FrameSpec

    torch.manual_seed(0)
    spec = FrameSpec(raw_width=128, raw_height=96, downscale=2)
    model = build_model("rgb-lstm", padded=True, input_height=48, input_width=64)
    return save_checkpoint(tmp_path / "tiny.pt", model, facts={"frame_spec": spec.to_dict()})


def test_the_study_drives_each_model_in_int8_too(tmp_path):
    pytest.importorskip("pybullet")
    from edge.analysis.__main__ import main
    from edge.metadata import read_metadata

    checkpoint = tiny_rgb_checkpoint(tmp_path)
    frames = np.random.default_rng(0).integers(0, 256, (8, 96, 128, 3), np.uint8)
    np.savez(tmp_path / "calibration.npz", rgb=frames)
    out = tmp_path / "study"
    argv = [str(checkpoint), "--out", str(out), "--laps", "0.01", "--conditions", "clean"]
    assert main(["closed-loop", *argv, "--int8", str(tmp_path / "missing.npz")]) == 2
    assert main(["closed-loop", *argv, "--int8", str(tmp_path / "calibration.npz")]) == 0
    assert read_metadata(out / "tiny-int8.onnx").precision == "int8"
    assert (out / "table.md").read_text().splitlines()[0] == "| condition | tiny | tiny-int8 |"
    runs = json.loads((out / "study.json").read_text())
    assert sorted(run["model"] for run in runs) == ["tiny", "tiny-int8"]


def test_the_study_drives_as_ray_tasks(tmp_path):
    pytest.importorskip("pybullet")
    pytest.importorskip("ray")
    from edge.analysis.__main__ import main

    checkpoint = tiny_rgb_checkpoint(tmp_path)
    out = tmp_path / "study"
    argv = [str(checkpoint), "--out", str(out), "--laps", "0.01", "--ray", "local"]
    assert main(["closed-loop", *argv, "--conditions", "clean", "carpet"]) == 0
    runs = json.loads((out / "study.json").read_text())
    assert sorted(run["condition"] for run in runs) == ["carpet", "clean"]
    assert all((out / run["plot"]).exists() and run["laps"] > 0 for run in runs)


def test_a_signal_ends_a_study_on_ray_at_once(tmp_path):
    """SIGTERM (as Ctrl-C) to a study on Ray stops it within seconds, cancels the drives in
    progress and says so (by default SIGTERM ends the process without shutting Ray down or a
    word, and Ctrl-C with a traceback)."""
    pytest.importorskip("pybullet")
    pytest.importorskip("ray")
    checkpoint = tiny_rgb_checkpoint(tmp_path)
    out = tmp_path / "study"
    command = [sys.executable, "-m", "edge.analysis", "closed-loop", str(checkpoint), "--out", str(out)]
    command += ["--laps", "1", "--duty", "0", "--ray", "local", "--conditions", "clean"]  # never ends
    study = subprocess.Popen(command, stderr=subprocess.PIPE)
    chunks: list[bytes] = []  # raw: tqdm ends its lines with \r

    def read() -> None:
        while chunk := os.read(study.stderr.fileno(), 4096):
            chunks.append(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while b"study (Ray)" not in b"".join(chunks) and time.monotonic() < deadline:
            assert study.poll() is None, b"".join(chunks).decode()
            time.sleep(0.2)
        time.sleep(3.0)  # the drive is under way
        study.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        code = study.wait(timeout=60)
        assert time.monotonic() - sent < 20
    finally:
        study.kill()
    reader.join(timeout=5)
    errors = b"".join(chunks).decode()
    assert code == 2 and "stopped by a signal" in errors, errors
    assert not (out / "study.json").exists() or json.loads((out / "study.json").read_text()) == []


def test_validation_drives_each_model_on_its_own_layouts_and_picks_the_most_laps(
    tmp_path, monkeypatch, capsys
):
    """Two runs of one recipe, chosen between by closed loop on validation layouts: layouts of
    neither training's nor the test's seeds, in halls outside the training palette."""
    pytest.importorskip("pybullet")
    import edge.analysis.study as study_module
    from edge.analysis.__main__ import main
    from edge.analysis.validation import VALIDATION_HALLS, VALIDATION_SEEDS
    from edge.sim.hall import PIPE_COLOURS
    from edge.sim.layouts import TEST_SEEDS, TRAINING_SEEDS
    from edge.sim.simulation import SimReport

    assert not set(VALIDATION_SEEDS) & set(TEST_SEEDS) and max(VALIDATION_SEEDS) < TRAINING_SEEDS
    assert not {tuple(hall["pipe_rgb"]) for hall in VALIDATION_HALLS} & set(PIPE_COLOURS)
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        tiny_rgb_checkpoint(tmp_path / name).rename(tmp_path / name / "best.pt")
    driven = []

    def drive(onnx, track, laps, duty, overrides, plot):
        driven.append((Path(onnx).stem, Path(track).stem, duty))
        report = SimReport(Path(track).stem)
        report.laps, report.crashed = (laps, False) if Path(onnx).stem == "b" else (0.4 * laps, True)
        return type("Outcome", (), {"report": report})(), None

    monkeypatch.setattr(study_module, "drive_model", drive)
    out = tmp_path / "validation"
    argv = [str(tmp_path / "a" / "best.pt"), str(tmp_path / "b" / "best.pt"), "--out", str(out)]
    assert main(["validate", *argv]) == 0
    assert capsys.readouterr().out.endswith(f"chosen: {tmp_path / 'b' / 'best.pt'}\n")
    assert {(model, track) for model, track, _ in driven} == {
        (model, f"validation-{seed}") for model in "ab" for seed in VALIDATION_SEEDS
    }
    assert all(duty is None for *_, duty in driven)  # each at its own training duty
    table = (out / "validation.md").read_text()
    assert "| b **(chosen)** |" in table and "| a | crash at 0.40 |" in table
    assert json.loads((out / "tracks" / "validation-700.json").read_text())["hall"] == VALIDATION_HALLS[0]
    assert main(["validate", str(tmp_path / "missing.pt"), "--out", str(out)]) == 2

    def past_the_line(onnx, track, laps, duty, overrides, plot):  # both lap; b stops a hair later
        report = SimReport(Path(track).stem)
        report.laps, report.crashed = laps + (0.002 if Path(onnx).stem == "b" else 0.0), False
        return type("Outcome", (), {"report": report})(), None

    monkeypatch.setattr(study_module, "drive_model", past_the_line)
    assert main(["validate", *argv]) == 0  # a tie: the first given is chosen
    assert capsys.readouterr().out.endswith(f"chosen: {tmp_path / 'a' / 'best.pt'}\n")


def test_the_alignment_comparison_puts_both_ways_side_by_side_and_says_what_has_not_run(tmp_path, capsys):
    from edge.analysis.__main__ import main as analysis_main

    for way, losses in (("camera", [0.007, 0.006, 0.008]), ("model", [0.005, 0.009])):
        runs = [
            {"architecture": "early-lstm", "seed": seed, "test_loss": loss}
            for seed, loss in enumerate(losses)
        ]
        runs.append({"architecture": "rgb-lstm", "seed": 0, "test_loss": 1.0})  # another model: left out
        (tmp_path / way).mkdir()
        (tmp_path / way / "open-loop.json").write_text(json.dumps({"runs": runs}))
    from edge.analysis.study_report import Run

    def drive(model, laps, crashed):  # a row as the study writes it
        return Run(model, "clean", "test-hall", laps, crashed, None, [], 0.0, None, None, "", 2.0).__dict__

    drives = [drive("camera-s0", 2.0, False), drive("model-s0", 0.61, True)]
    (tmp_path / "study.json").write_text(json.dumps(drives))
    out = tmp_path / "alignment" / "early-lstm.md"
    arguments = ["--camera-sweep", str(tmp_path / "camera"), "--model-sweep", str(tmp_path / "model")]
    assert (
        analysis_main(["alignment", *arguments, "--study", str(tmp_path / "study.json"), "--out", str(out)])
        == 0
    )
    text = out.read_text()
    assert "| aligned by the camera, then downscaled | 7.00 | 6.00 | 8.00 | 7.00 ± 1.00 |" in text
    assert "| aligned at model resolution | 5.00 | 9.00 | — | 7.00 ± 2.83 |" in text
    assert "| aligned by the camera, then downscaled | 0 | 2.00 of 2 |" in text
    assert "| aligned at model resolution | 0 | 0.61 of 2 ✗ |" in text
    assert "4 drives have not run yet" in text  # seeds 1 and 2 of both ways
    assert (
        analysis_main(
            ["alignment", *arguments[:2], "--model-sweep", str(tmp_path), "--study", "x", "--out", str(out)]
        )
        == 2
    )
    assert "no open-loop.json" in capsys.readouterr().err


def test_the_alignment_comparison_of_two_trained_models_reads_their_checkpoints_and_studies(tmp_path, capsys):
    from edge.analysis.__main__ import main as analysis_main
    from edge.analysis.study_report import Run
    from edge.models import build_model, save_checkpoint

    model = build_model("early-lstm", padded=True, input_height=48, input_width=64)
    arguments = []
    for way, test, drives in (
        ("camera", 0.0021, [("clean", 5.0, False), ("dark hall", 5.0, False)]),
        ("model", 0.0034, [("clean", 1.61, True)]),  # the dark hall not driven yet
    ):
        facts = {"training": {"architecture": "early-lstm"}, "split": {"test": [3, 7]}, "epoch": 4}
        (tmp_path / way / "early-lstm").mkdir(parents=True)
        checkpoint = save_checkpoint(
            tmp_path / way / "early-lstm" / "best.pt",
            model,
            facts={**facts, "val_loss": 0.003, "test_loss": test},
        )
        rows = [
            Run("early-lstm", c, "test-hall", laps, crashed, None, [], 0.0, None, None, "", 5.0).__dict__
            for c, laps, crashed in drives
        ]
        rows.append(
            Run("rgb-lstm", "clean", "test-hall", 0.1, True, None, [], 0.0, None, None, "", 5.0).__dict__
        )
        (tmp_path / way / "study.json").write_text(json.dumps(rows))
        arguments += [f"--{way}-run", str(checkpoint), str(tmp_path / way / "study.json")]
    out = tmp_path / "early-lstm-study.md"
    assert analysis_main(["alignment", *arguments, "--out", str(out)]) == 0
    text = out.read_text()
    assert "EARLY-LSTM at the study's recipe" in text and "on the same test recordings" in text
    assert "| aligned by the camera, then downscaled | " in text and "| 4 | 3.00 | 2.10 |" in text
    assert "| 4 | 3.00 | 3.40 |" in text
    assert "| clean | 5.00 of 5 | 1.61 of 5 ✗ |" in text and "| dark hall | 5.00 of 5 | — |" in text
    assert "then downscaled: passed 2 of 2 drives" in text
    assert "passed 0 of 1 drives" in text and "1 drives have not run yet" in text
    assert analysis_main(["alignment", *arguments[:3], "--out", str(out)]) == 2
    assert "--camera-run and --model-run" in capsys.readouterr().err
    assert analysis_main(["alignment", *arguments[:5], str(tmp_path / "none.json"), "--out", str(out)]) == 2
    assert "none.json: no such file" in capsys.readouterr().err
    # Two models tested on other recordings are not compared as if alike.
    save_checkpoint(
        Path(arguments[4]),
        model,
        facts={**facts, "split": {"test": [1]}, "val_loss": 0.003, "test_loss": 0.1},
    )
    assert analysis_main(["alignment", *arguments, "--out", str(out)]) == 0
    assert "(**the test recordings differ**)" in out.read_text()


def test_a_model_that_aligns_depth_itself_is_driven_and_drawn_on_the_depth_cameras_own_frames(tmp_path):
    pytest.importorskip("pybullet")
    from edge.analysis.__main__ import main
    from edge.models.checkpoint import save_checkpoint
    from edge.preprocess import FrameSpec

    torch.manual_seed(0)
    spec = FrameSpec(raw_width=128, raw_height=96, downscale=2, filter="area", depth_align_at="model")
    model = build_model("early-lstm", padded=True, input_height=48, input_width=64)
    checkpoint = save_checkpoint(tmp_path / "aligning.pt", model, facts={"frame_spec": spec.to_dict()})
    out = tmp_path / "study"
    assert (
        main(["closed-loop", str(checkpoint), "--out", str(out), "--laps", "0.01", "--conditions", "clean"])
        == 0
    )
    (row,) = json.loads((out / "study.json").read_text())
    assert row["model"] == "aligning" and row["condition"] == "clean"
    assert (out / "attention-aligning.png").stat().st_size > 1000


def test_the_out_of_distribution_family_is_the_one_declared_before_training_and_lies_outside_it():
    import hashlib

    from edge.analysis.conditions import OOD_FAMILY, OOD_FAMILY_SHA256, declared_ood, ood_family
    from edge.sim.hall import Hall
    from edge.sim.track import TRACKS

    assert hashlib.sha256(OOD_FAMILY.read_bytes()).hexdigest() == OOD_FAMILY_SHA256
    family = ood_family()
    for layout in family["layouts"]:  # the track files are the declared ones
        track_file = TRACKS / f"{layout['track']}.json"
        assert hashlib.sha256(track_file.read_bytes()).hexdigest() == layout["track_sha256"]
    rng = np.random.default_rng(1)
    drawn = [Hall.randomized(rng) for _ in range(2000)]
    for hall in family["halls"]:
        declared = Hall.of({"hall": hall["hall"]})  # valid as a hall
        outside = [
            declared.pipe_stripe_rgb is not None,
            declared.ambient is not None and declared.ambient < min(h.ambient for h in drawn),
            declared.exposure > max(h.exposure for h in drawn),
            declared.floor_shade < min(h.floor_shade for h in drawn),
            max(declared.white_balance) > max(max(h.white_balance) for h in drawn),
        ]
        assert any(outside), hall["name"]
    assert len(declared_ood()) == len(family["halls"]) + len(family["layouts"])


def test_the_verdicts_count_each_architectures_seeds_with_a_wilson_interval():
    from edge.analysis.evidence import architecture_of, group_of, kn, rank_correlation, verdicts, wilson
    from edge.analysis.study_report import Run

    assert architecture_of("early-lstm-s2") == ("early-lstm", 2) and architecture_of("rgb-cfc") == (
        "rgb-cfc",
        0,
    )
    low, high = wilson(8, 10)  # the textbook case: 0.49 … 0.94
    assert round(low, 2) == 0.49 and round(high, 2) == 0.94 and wilson(0, 5)[0] == 0.0
    assert kn(3, 3) == "3/3 (44–100 %)" and kn(0, 0) == "—"
    assert group_of("noise 0.2") == group_of("clean") != group_of("noise 0.2 unclipped")
    assert group_of("delay 66 ms, unseen layout 2").startswith("the car's delay")
    assert group_of("ood layout 1").endswith("layouts") and group_of("ood hall: dim").endswith("halls")

    def run(model, condition, crashed):
        return Run(model, condition, "t", 1.0 if crashed else 5.0, crashed, 0.5 if crashed else None, [], 0.0,
                   None, None, "p.png", 5.0)  # fmt: skip

    runs = [run(f"early-lstm-s{seed}", "clean", crashed=seed == 2) for seed in range(3)]
    runs += [run("rgb-lstm-s0", "clean", True), run("rgb-lstm-s0", "ood hall: dim", True)]
    lines = verdicts(runs, ["early-lstm", "rgb-lstm"])
    assert lines[2].startswith("| early-lstm | 3 | 2/3 (21–94 %) |") and "0/2" in lines[3]
    assert "+1.00" in rank_correlation([1, 2, 3, 4, 5], [0.1, 0.2, 0.3, 0.5, 0.9]) and "does not" in (
        rank_correlation([1, 2, 3, 4, 5], [0.1, 0.2, 0.3, 0.5, 0.9])
    )
    assert "predicts" in rank_correlation([1, 2, 3, 4, 5], [0.9, 0.6, 0.5, 0.2, 0.1])


def test_noise_to_failure_stops_at_each_models_first_failure_reuses_the_study_and_resumes(
    tmp_path, monkeypatch
):
    from edge.analysis import noise_failure
    from edge.analysis.study_report import Run

    driven = []
    limit = {"a-s0": (1.0, 0.5), "a-s1": (None, 0.2)}  # fails from this variance on (clipped, unclipped)

    def drive_row(onnx, name, condition, where, laps, duty, overrides, out):
        variance, clip = overrides["sim.noise_variance"], overrides["sim.noise_clip"]
        driven.append((name, condition))
        fails_from = limit[name][0 if clip else 1]
        crashed = fails_from is not None and variance >= fails_from
        (out / f"{name}-{len(driven)}.png").write_bytes(b"x")
        reached, at = (0.5, 0.5) if crashed else (laps, None)
        plot = f"{name}-{len(driven)}.png"
        return Run(name, condition, where, reached, crashed, at, [], 0.0, None, None, plot, laps)

    monkeypatch.setattr(noise_failure, "drive_row", drive_row)
    monkeypatch.setattr(
        noise_failure, "study_models", lambda checkpoints, out: [(c.stem, c) for c in checkpoints]
    )
    (tmp_path / "old.png").write_bytes(b"x")  # the study drove noise 0.1 already
    old = Run("a-s0", "noise 0.1", "test-hall", 5.0, False, None, [], 0.0, None, None, "old.png", 5.0)
    (tmp_path / "study.json").write_text(json.dumps([old.__dict__]))
    models = [tmp_path / "a-s0.onnx", tmp_path / "a-s1.onnx"]
    results = noise_failure.noise_to_failure(models, tmp_path, laps=5.0)
    assert results == {
        "a-s0": {"clipped": 1.0, "unclipped": 0.5},
        "a-s1": {"clipped": None, "unclipped": 0.2},
    }
    assert ("a-s0", "noise 0.1") not in driven and ("a-s0", "noise 2") not in driven  # reused; stopped
    assert (tmp_path / "noise-to-failure.png").stat().st_size > 1000
    before = len(driven)
    assert noise_failure.noise_to_failure(models, tmp_path, laps=5.0) == results and len(driven) == before
