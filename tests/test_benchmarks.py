"""edge-bench: the MAC counter on a graph counted by hand, and the quick run end to end."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from benchmarks.bench import BUNDLED
from benchmarks.bench import main as bench_main
from benchmarks.macs import count_macs
from export.onnx_export import export_untrained
from runtime.versions import cpu

BUNDLED_EARLY = BUNDLED / "early-lstm.onnx"


def test_macs_are_counted_per_conv_matmul_and_gemm(tmp_path):
    import numpy as np

    pixels = numpy_helper.from_array(np.zeros((5, 12), np.uint8), "p")
    taps = numpy_helper.from_array(np.zeros((12, 4), np.int8), "t")
    weight = numpy_helper.from_array(np.zeros((8, 3, 5, 5), np.float32), "w")
    matrix = numpy_helper.from_array(np.zeros((14, 6), np.float32), "m")
    gemm_w = numpy_helper.from_array(np.zeros((2, 8 * 6 * 6), np.float32), "g")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], strides=[2, 2]),  # 8×6×14 out, 3·5·5 each
        helper.make_node("MatMul", ["c", "m"], ["mm"]),  # [1, 8, 6, 14] @ [14, 6]
        helper.make_node("Flatten", ["mm"], ["f"]),
        helper.make_node("Gemm", ["f", "g"], ["y"], transB=1),  # [1, 288] @ [288, 2]
        helper.make_node("MatMulInteger", ["p", "t"], ["i"]),  # [5, 12] @ [12, 4], int8
    ]
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 15, 31])],
        [
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2]),
            helper.make_tensor_value_info("i", TensorProto.INT32, [5, 4]),
        ],
        [weight, matrix, gemm_w, pixels, taps],
    )
    path = tmp_path / "tiny.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)]), path)
    integer = 5 * 4 * 12
    expected = 8 * 6 * 14 * 3 * 25 + 8 * 6 * 6 * 14 + 2 * 288 + integer
    assert count_macs(path) == {"total": expected, "int8": integer}


def test_quick_run_writes_json_table_and_plot(tmp_path, capsys):
    from benchmarks.settings import ALIGNED_IN_MODEL, EDGE_RUN

    assert bench_main(["--quick", "--out", str(tmp_path)]) == 0
    record, aligned = json.loads((tmp_path / "results.json").read_text())
    assert record["model"] == "early-lstm" and record["cpu"] and record["setting"] == EDGE_RUN.name
    # An RGB-D model is also measured with depth aligned in its graph (the car's path).
    assert aligned["setting"] == ALIGNED_IN_MODEL.name and aligned["memory"]["total_ms"]["p50"] > 0
    here = cpu()  # every figure says where it was measured: the CPU class and its ISA features
    assert record["cpu_class"] == here["cpu_class"] and record["isa"] == here["isa"]
    loop = record["memory"]
    assert (
        loop["steps"] == 100
        and 0 < loop["total_ms"]["p50"] <= loop["total_ms"]["p99"] <= loop["total_ms"]["max"]
    )
    assert loop["fps"] > 0 and record["macs"] > record["macs_int8"] > 10e6
    assert record["paced_30"]["offered_fps"] == 30 and record["paced_30"]["drops"] >= 0
    assert record["paced_30"]["frame_to_command_ms"]["p50"] >= record["paced_30"]["total_ms"]["p50"]
    assert record["paper"]["step_ms"]["p50"] > 0 and record["ort_default"]["step_ms"]["p50"] > 0
    # What each takes of the CPU per frame at the camera's pace: at least its own step, at
    # most both cores for the whole frame interval.
    for paced in (record["paced_30"], record["ort_default"]["paced_30"]):
        assert paced["total_ms"]["p50"] * 0.5 <= paced["cpu_ms_per_step"] <= 2 * 1000 / 30
    constant = record["constant_job"]["step_ms"]  # the machine's own tail, in the same turns
    assert 0 < constant["p50"] <= constant["p99"] <= constant["max"]
    assert (tmp_path / "latency.png").stat().st_size > 1000
    table = (tmp_path / "results.md").read_text()
    assert "| early-lstm |" in table
    assert "| e2e p99 − p50 | constant job p50 | constant job p99 − p50 |" in table
    assert "early-lstm, depth aligned at model resolution: e2e p50" in table
    summary = (tmp_path / "summary.md").read_text()
    assert "| EARLY-LSTM |" in summary
    with_alignment = aligned["memory"]["total_ms"]
    assert f"| {with_alignment['p50']:.2f} / {with_alignment['p99']:.2f} |" in summary
    assert f"({here['cpu_class']}: {' '.join(here['isa'])}), onnxruntime {record['onnxruntime']}" in summary
    excess = constant["p99"] - constant["p50"]
    assert f"p50 {constant['p50']:.2f} ms) had p99 − p50 = {excess:.2f} ms;" in summary


def test_pinning_puts_each_onnxruntime_worker_on_its_own_cpu_and_the_loop_gets_its_cores_back(tmp_path):
    from benchmarks.measure import pin_workers, run_loop
    from benchmarks.settings import EXPLORE
    from runtime.inference import session_options

    # onnxruntime numbers processors from 1 and pins only its workers (threads - 1 of them).
    key = "session.intra_op_thread_affinities"
    assert pin_workers(session_options(3), [4, 6, 7]).get_session_config_entry(key) == "7;8"
    assert pin_workers(session_options(2), [0, 1]).get_session_config_entry(key) == "2"
    with pytest.raises(RuntimeError, match="does not have configuration"):
        session_options(2).get_session_config_entry(key)
    pinned = next(setting for setting in EXPLORE if setting.pinned)
    cores = os.sched_getaffinity(0)
    model = export_untrained("rgb-lstm", tmp_path, 2)
    chunk = run_loop(model, 10, None, pinned)
    assert len(chunk["rows"]) == 10 and os.sched_getaffinity(0) == cores


def test_the_lanczos_setting_runs_its_own_model_and_measures_its_own_preprocessing(tmp_path):
    from argparse import Namespace

    from benchmarks.bench import bench_model
    from benchmarks.report import filter_cost
    from benchmarks.settings import EDGE_RUN, EXPLORE, SPEC, spec_of
    from edge.metadata import read_metadata

    assert spec_of(EDGE_RUN).filter == SPEC.filter == "area"  # edge-run's headline is the data new models get
    lanczos = next(setting for setting in EXPLORE if setting.filter == "lanczos")
    model = export_untrained("early-lstm", tmp_path, 2, SPEC)
    args = Namespace(steps=10, rounds=1, baseline_steps=4, paced_frames=6)
    (boxed, paper), _ = bench_model("early-lstm", model, [EDGE_RUN, lanczos], args)
    assert read_metadata(tmp_path / "early-lstm-lanczos.onnx").frame.filter == "lanczos"
    assert boxed["macs_int8"] < paper["macs_int8"] / 2  # its own file, with far more integer MACs
    assert boxed["preprocess"]["step_ms"]["p50"] > 0 and paper["preprocess"]["step_ms"]["p50"] > 0
    records = [{"model": "early-lstm", **record} for record in (boxed, paper)]
    (line,) = filter_cost(records)
    assert "early-lstm, 2 threads, no spin, lanczos filter: the preprocessing alone p50" in line
    assert "(area, edge-run's setting)" in line


def test_the_int8_settings_quantize_the_area_model(tmp_path):
    from argparse import Namespace

    from benchmarks.bench import bench_model
    from benchmarks.settings import EDGE_RUN, EXPLORE, SPEC
    from edge.metadata import read_metadata

    two, one = (setting for setting in EXPLORE if setting.filter is None and setting.int8)
    model = export_untrained("early-lstm", tmp_path, 2, SPEC)
    args = Namespace(steps=10, rounds=1, baseline_steps=4, paced_frames=6)
    (_, record, single), _ = bench_model("early-lstm", model, [EDGE_RUN, two, one], args)
    int8 = read_metadata(tmp_path / "early-lstm.int8.onnx")
    assert int8.frame.filter == "area" and int8.precision == "int8"
    assert record["filter"] == "area" and record["int8_steering_max_abs_error_rad"] < 1e-2
    assert record["macs_int8"] > 0.5 * record["macs"]  # the inner convolutions run in int8
    # the preprocessing alone is measured again only where the filter or session options differ
    assert (two.threads, one.threads) == (2, 1) and "preprocess" not in record and "preprocess" in single


def test_another_first_setting_is_the_one_measured_against_the_baselines(tmp_path):
    from argparse import Namespace

    from benchmarks.bench import bench_model
    from benchmarks.report import summary
    from benchmarks.settings import SETTINGS, SPEC

    setting = SETTINGS["1 thread, no spin, int8"]
    model = export_untrained("early-lstm", tmp_path, 2, SPEC)  # as edge-bench exports the architectures
    args = Namespace(steps=10, rounds=1, baseline_steps=4, paced_frames=6)
    (record,), latencies = bench_model("early-lstm", model, [setting], args)
    assert record["setting"] == setting.name and record["filter"] == "area"
    assert record["paper"]["step_ms"]["p50"] > 0 and record["paced_60"]["offered_fps"] == 60
    assert len(latencies) == 10
    table = summary([{"model": "early-lstm", **record}])
    assert table.startswith(f"Setting: {setting.name}.") and "| EARLY-LSTM |" in table
    with pytest.raises(SystemExit):
        bench_main(["--setting", "3 threads", "--out", str(tmp_path)])


def test_the_openvino_comparison_says_what_to_install_when_the_plugin_is_missing(monkeypatch, tmp_path):
    from benchmarks.openvino import main

    monkeypatch.setitem(sys.modules, "onnxruntime_ep_openvino", None)  # importing it fails
    with pytest.raises(SystemExit, match="pip install onnxruntime-ep-openvino"):
        main([str(tmp_path / "model.onnx")])


def test_the_filter_comparison_reads_runs_study_and_bench_into_one_table(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import filter_comparison

    from edge.models import build_model, save_checkpoint

    losses = {"lanczos-s0": 4.0e-3, "lanczos-s1": 5.0e-3, "area-s0": 6.0e-3, "area-s1": 8.0e-3}
    for run, loss in losses.items():
        (tmp_path / "runs" / run).mkdir(parents=True)
        facts = {"epoch": 3, "val_loss": loss / 2, "test_loss": loss}
        save_checkpoint(tmp_path / "runs" / run / "best.pt", build_model("rgb-lstm"), facts)
    (tmp_path / "runs" / "study").mkdir()  # not a run: left out
    drive = {"laps_target": 1.0, "crash_fraction": None, "laps": 1.0, "crashed": False}
    study = [{**drive, "model": run, "condition": "clean"} for run in losses]
    study.append({**drive, "model": "area-s1", "condition": "dark hall", "crashed": True, "laps": 0.25})
    study.append({**drive, "model": "area-s0", "condition": "dark hall", "crashed": True, "laps": 1.0})
    (tmp_path / "study").mkdir()
    (tmp_path / "study" / "study.json").write_text(json.dumps(study))
    step = {"total_ms": {"p50": 3.0, "p99": 5.0}}
    bench = [
        {"model": "early-lstm", "setting": "2 threads, no spin (edge-run)", "cpu": "x", "memory": step,
         "preprocess": {"step_ms": {"p50": 2.0, "p99": 3.0}}},
        {"model": "early-lstm", "setting": "2 threads, no spin, area filter", "cpu": "x",
         "memory": {"total_ms": {"p50": 2.0, "p99": 4.0}},
         "preprocess": {"step_ms": {"p50": 1.0, "p99": 1.5}}},
        {"model": "early-lstm", "setting": "1 thread, no spin", "cpu": "x", "memory": step},
    ]  # fmt: skip
    (tmp_path / "bench.json").write_text(json.dumps(bench))
    argv = ["--runs", str(tmp_path / "runs"), "--study", str(tmp_path / "study"), "--out", str(tmp_path)]
    assert filter_comparison.main([*argv, "--bench", str(tmp_path / "bench.json")]) == 0
    table = (tmp_path / "comparison.md").read_text()
    assert "| preprocessing alone p50 (ms) | 2.00 | 1.00 |" in table
    assert "| test MSE ×10⁻³, mean ± std over seeds | 4.50 ± 0.71 (4.00, 5.00) | 7.00 ± 1.41" in table
    assert "| clean | **lapped** | **lapped** | **lapped** | **lapped** |" in table
    assert "| dark hall | — | — | lapped, then a crash | crash at 0.25 laps |" in table
    assert "| **conditions lapped** | **1 of 2** | **1 of 2** | **2 of 2** | **1 of 2** |" in table
    assert (tmp_path / "comparison.png").stat().st_size > 1000


def test_the_int8_comparison_prints_both_latencies_and_the_held_out_steering_error(tmp_path, capsys):
    from benchmarks.int8 import main
    from edge.preprocess import FrameSpec
    from tests.support import record_episode

    model = export_untrained("rgb-lstm", tmp_path, 2, FrameSpec(raw_width=424, raw_height=240, downscale=2))
    episode, _ = record_episode(tmp_path / "episodes", 6, seed=1)
    frames = ["--frames", "3", "--steps", "8"]
    assert main([str(model), "--calibration", str(episode), "--held-out", str(episode), *frames]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| rgb-lstm")]
    _, _, fp32, int8, ratio, calibration, held_out, _ = row.split("|")
    for cell in (fp32, int8, calibration, held_out):
        first, second = (float(value) for value in cell.split("/"))
        assert 0 <= second and (first >= second if cell in (calibration, held_out) else first <= second)
    assert float(ratio) > 0


def test_tune_writes_the_fastest_loop_setting_into_the_cars_config_keeping_its_comments(tmp_path, capsys):
    from runtime.config import load_config

    config = tmp_path / "car.toml"
    config.write_text('[model]\npath = "m.onnx"  # the car\'s model\nthreads = 2\n\n[speed]\nduty = 0.05\n')
    model = export_untrained("early-lstm", tmp_path, 2)
    arguments = ["--quick", "--tune", str(model), "--config", str(config), "--out", str(tmp_path)]
    assert bench_main(arguments) == 0
    out = capsys.readouterr().out
    assert "**(chosen)**" in out and "| 2 threads, spin" in out  # onnxruntime's own default among them
    text = config.read_text()
    assert "# the car's model" in text and "edge-bench --tune" in text and cpu()["cpu_class"] in text
    loaded = load_config(config)
    assert loaded.model.threads in (1, 2) and isinstance(loaded.model.spinning, bool)
    assert loaded.model.path == "m.onnx" and loaded.speed.duty == 0.05


def test_tune_prefers_fewer_threads_and_no_spinning_when_they_are_as_fast():
    from benchmarks.tune import candidates, choose

    settings = candidates(2)
    p50 = {"1 thread, no spin": 5.1, "1 thread, spin": 5.0, "2 threads, no spin": 3.05,
           "2 threads, spin": 3.0}  # fmt: skip
    records = {name: {"total_ms": {"p50": value}} for name, value in p50.items()}
    assert choose(settings, records).name == "2 threads, no spin"  # within 3 % of the fastest
    records["2 threads, no spin"]["total_ms"]["p50"] = 3.5
    assert choose(settings, records).name == "2 threads, spin"


def test_a_paced_tune_picks_the_fastest_setting_within_the_cpu_budget_per_frame():
    from benchmarks.tune import candidates, choose

    settings = candidates(2)
    measured = {
        "1 thread, no spin": (5.0, 5.9),
        "1 thread, spin": (4.9, 34.0),
        "2 threads, no spin": (5.2, 6.1),
        "2 threads, spin": (3.4, 37.4),
    }  # fmt: skip  (frame→command p50, CPU ms per frame)
    records = {
        name: {"frame_to_command_ms": {"p50": p50}, "total_ms": {"p50": 1.0}, "cpu_ms_per_step": cpu}
        for name, (p50, cpu) in measured.items()
    }
    assert choose(settings, records).name == "2 threads, spin"  # no budget: the fastest
    assert choose(settings, records, cpu_budget_ms=16.7).name == "1 thread, no spin"
    assert choose(settings, records, cpu_budget_ms=2.0).name == "1 thread, no spin"  # none fits: least CPU


def test_tune_at_the_cameras_rate_measures_paced_loops_and_says_its_budget(tmp_path, capsys):
    model = export_untrained("early-lstm", tmp_path, 2)
    arguments = ["--quick", "--tune", str(model), "--tune-fps", "60", "--out", str(tmp_path)]
    assert bench_main(arguments) == 0
    out = capsys.readouterr().out
    assert "frame→cmd p50 ms" in out and "**(chosen)**" in out
    assert "at 60 fps, CPU ≤ 8.3 ms per frame: frame→command p50" in out
    with pytest.raises(SystemExit):
        bench_main(["--quick", "--cpu-budget", "5", "--out", str(tmp_path)])


def test_the_headline_is_the_bundled_model_as_shipped_at_the_cameras_rate_beside_the_paper_way(
    tmp_path, capsys
):
    from benchmarks.by_cpu import main

    def paced(p50, p99, cpu=4.0, drops=0):
        return {"frame_to_command_ms": {"p50": p50, "p99": p99}, "cpu_ms_per_step": cpu, "drops": drops}

    def record(model, shipped, **extra):
        return {"model": model, "architecture": model.removesuffix(".onnx"), "shipped": shipped,
                "setting": "2 threads, no spin (edge-run)", "cpu": "AMD EPYC", "cpu_class": "x86-64 AVX2",
                "memory": {"total_ms": {"p50": 1.9, "p99": 2.6}}, **extra}  # fmt: skip

    paper = {"step_ms": {"p50": 6.0}, "paced_30": paced(8.75, 9.9)}
    bundled = record("early-lstm.onnx", "edge/sim/models/early-lstm.onnx", paced_30=paced(3.5, 4.4, 5.2),
                     paced_60=paced(3.1, 4.0, drops=1), paper=paper)  # fmt: skip
    wide = [record(name, "", paced_30=paced(p50, p50 + 1), paper={"step_ms": {"p50": 12.0}})
            for name, p50 in (("early-lstm", 5.5), ("dcn-lstm", 7.25))]  # fmt: skip
    (tmp_path / "run.json").write_text(
        json.dumps([bundled, *wide, record("x", "")])
    )  # x: not a first setting
    assert main([str(tmp_path / "run.json")]) == 0
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| x86-64")]
    assert row.startswith(
        "| x86-64 AVX2 | AMD EPYC | 3.50 / 4.40, 5.2 | 3.10 / 4.00 | 8.75 (2.5×) | 1.90 / 2.60 | 0 / 1 |"
    )
    assert "| 5.50–7.25 (2) |" in row
    old = {k: v for k, v in wide[0].items() if k not in ("architecture", "shipped")}  # before this headline
    (tmp_path / "old.json").write_text(json.dumps([old]))
    assert main([str(tmp_path / "old.json")]) == 0
    assert "| — | — | — | — | — | — |" in capsys.readouterr().out
    (tmp_path / "empty.json").write_text("[]")
    assert main([str(tmp_path / "empty.json")]) == 2 and "no edge-bench record" in capsys.readouterr().err


def test_every_model_is_set_against_onnxruntimes_defaults_at_p50_and_p99(tmp_path, capsys):
    from benchmarks.by_cpu import main

    def record(model, ours, theirs):
        where = {"cpu": "AMD EPYC", "cpu_class": "x86-64 AVX2", "paper": {"step_ms": {"p50": 9.0}}}
        return {"model": model, **where, "memory": {"total_ms": {"p50": ours[0], "p99": ours[1]}},
                "ort_default": {"step_ms": {"p50": theirs[0], "p99": theirs[1]}}}  # fmt: skip

    run = [record("early-lstm", (2.0, 3.0), (1.9, 3.5)), record("rgb-lstm", (1.5, 2.0), (1.5, 1.8))]
    (tmp_path / "avx2.json").write_text(json.dumps(run))
    assert main(["--ort-defaults", str(tmp_path / "avx2.json")]) == 0
    out = capsys.readouterr().out
    assert "| EARLY-LSTM | 2.00 / 1.90 | 3.00 / 3.50 |" in out
    assert "as fast or faster at p50 for 1 of 2 models, at p99 for 1 of 2 (AMD EPYC, x86-64 AVX2)" in out
    for r, (ours, theirs) in zip(run, ((3.5, 17.6), (2.9, 15.0)), strict=True):  # a run that has them
        r["paced_30"], r["ort_default"]["paced_30"] = {"cpu_ms_per_step": ours}, {"cpu_ms_per_step": theirs}
    (tmp_path / "avx2.json").write_text(json.dumps(run))
    assert main(["--ort-defaults", str(tmp_path / "avx2.json")]) == 0
    assert "| EARLY-LSTM | 2.00 / 1.90 | 3.00 / 3.50 | 3.5 / 17.6 ms |" in capsys.readouterr().out


def test_a_shipped_model_file_is_measured_as_it_is_beside_the_paper_way(tmp_path):
    """Its own raw resolution and depth path (rs.align where its metadata says the camera
    aligns), and the paper-style pipeline through the same loop at both rates; what it derives
    (the graph-aligned variant) lands in the run's directory, not beside the shipped file."""
    shipped_before = sorted(BUNDLED.iterdir())
    assert bench_main([str(BUNDLED_EARLY), "--steps", "20", "--paced-frames", "24", "--baseline-steps", "6",
                       "--rounds", "2", "--explore", "--out", str(tmp_path)]) == 0  # fmt: skip
    first, aligned = json.loads((tmp_path / "results.json").read_text())
    assert first["model"] == "early-lstm.onnx" and first["shipped"] == str(BUNDLED_EARLY)
    assert first["resolution"] == "424x240" and first["aligned_by_librealsense"] is True
    assert aligned["aligned_by_librealsense"] is False  # the graph aligns instead
    assert sorted(BUNDLED.iterdir()) == shipped_before and list((tmp_path / "models").rglob("*.onnx"))
    for fps in (30, 60):
        ours, theirs = first[f"paced_{fps}"], first["paper"][f"paced_{fps}"]
        assert ours["offered_fps"] == theirs["offered_fps"] == fps
        assert ours["frame_to_command_ms"]["p50"] > 0 and theirs["frame_to_command_ms"]["p50"] > 0
    with pytest.raises(SystemExit):
        bench_main([str(tmp_path / "missing.onnx"), "--out", str(tmp_path)])
