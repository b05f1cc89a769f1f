"""Export: all 20 architectures to ONNX, parity with torch, metadata, verify, bad input."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from edge.metadata import METADATA_KEY, MetadataError, read_metadata
from edge.models import ARCHITECTURES, build_model, save_checkpoint
from edge.preprocess import FILTERS, FrameSpec, frame_feeds
from edge.preprocess_graph import Downscaler
from edge.synthetic_frames import synthetic_frames
from edge.verify import verify_model
from export.cli import main as export_main
from export.onnx_export import ExportError, export_checkpoint
from export.quantize import quantize_model
from runtime.frames import Frameset
from runtime.inference import OnnxPolicy
from tests.support import record_episode

# Half the camera's resolution, downscaled 2× to the same 212×120 model input: the full
# preprocessing path at a quarter of the pixels, so that all 20 exports stay quick.
HALF = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def checkpoint(tmp_path, architecture, intrinsics, spec=HALF, options=None, **facts):
    torch.manual_seed(0)
    model = build_model(architecture, normalization="zscore", intrinsics=intrinsics, **(options or {}))
    facts = {"frame_spec": spec.to_dict(), "steering_limits_rad": [-0.35, 0.35], **facts}
    return save_checkpoint(tmp_path / f"{architecture}.pt", model, facts=facts)


@pytest.mark.parametrize("offsets", ["authors", "aligned"])
def test_the_other_zacn_offsets_export_and_match_torch(tmp_path, intrinsics, offsets):
    path = checkpoint(tmp_path, "zacn-lstm", intrinsics, options={"zacn_offsets": offsets})
    report = export_checkpoint(path, tmp_path / "zacn.onnx", parity_steps=8)
    assert report.steering_max_abs_diff <= 1e-4 and report.state_max_abs_diff <= 1e-4


@pytest.mark.parametrize("architecture", ARCHITECTURES)
def test_every_architecture_exports_and_matches_torch(tmp_path, intrinsics, architecture):
    path = checkpoint(tmp_path, architecture, intrinsics, dataset="unit-test")
    output = tmp_path / f"{architecture}.onnx"
    report = export_checkpoint(path, output, parity_steps=32)
    assert report.steps == 32
    assert report.steering_max_abs_diff <= 1e-4
    assert report.state_max_abs_diff <= 1e-4

    metadata = read_metadata(output)
    model = build_model(architecture, intrinsics=intrinsics)
    assert metadata.architecture == architecture
    assert metadata.frame == HALF
    assert metadata.steering_limits_rad == (-0.35, 0.35)
    assert metadata.normalization == "zscore"
    assert [s.shape for s in metadata.state] == [(1, size) for size in model.state_sizes]
    assert metadata.checkpoint_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert metadata.training == {"dataset": "unit-test"}
    assert metadata.intrinsics == intrinsics
    assert metadata.uses_depth == (not architecture.startswith("rgb"))
    verify_model(output)


def test_full_camera_resolution_export_declares_raw_camera_inputs(tmp_path, intrinsics):
    path = checkpoint(tmp_path, "early-lstm", intrinsics, spec=FrameSpec())
    output = tmp_path / "early-lstm.onnx"
    report = export_checkpoint(path, output, parity_steps=4)
    assert report.ok
    session = ort.InferenceSession(str(output), providers=["CPUExecutionProvider"])
    inputs = {item.name: (item.type, item.shape) for item in session.get_inputs()}
    assert inputs["rgb"] == ("tensor(uint8)", [1, 480, 848, 3])
    assert inputs["depth"] == ("tensor(uint16)", [1, 480, 848])
    assert inputs["depth_bytes"] == ("tensor(uint8)", [1, 480, 1696])
    assert inputs["state_h"] == ("tensor(float)", [1, 64])
    assert [item.name for item in session.get_outputs()] == [
        "steering",
        "next_state_h",
        "next_state_c",
    ]


@pytest.mark.parametrize("spec", [dataclasses.replace(HALF, filter=f) for f in FILTERS], ids=FILTERS)
def test_the_exported_model_sees_the_dataset_builders_frames_bit_for_bit(tmp_path, intrinsics, spec):
    """The file's own preprocessing nodes, read out at their end, against the Downscaler that
    builds datasets: training data and the car see the same numbers."""
    path = checkpoint(tmp_path, "early-lstm", intrinsics, spec=spec)
    output = tmp_path / "early-lstm.onnx"
    report = export_checkpoint(path, output, parity_steps=8)
    assert report.steering_max_abs_diff <= 1e-4 and read_metadata(output).frame == spec
    proto = onnx.load(output)
    for name in ("rgb_small", "depth_small"):
        proto.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    metadata = read_metadata(output)
    state = {spec.input: np.zeros(spec.shape, np.float32) for spec in metadata.state}
    downscaler = Downscaler(spec)
    for rgb, depth in synthetic_frames(spec, 3, seed=9):
        rgb_small, depth_small = session.run(
            ["rgb_small", "depth_small"], {**frame_feeds(rgb, depth), **state}
        )
        expected_rgb, expected_depth = downscaler(rgb, depth)
        assert np.array_equal(rgb_small[0].transpose(1, 2, 0), expected_rgb)  # the network's planar layout
        assert np.array_equal(depth_small[0], expected_depth)


def test_a_model_exported_before_depth_bytes_still_steps(tmp_path, intrinsics):
    """Older files take depth once: the car feeds what the metadata lists."""
    path = checkpoint(tmp_path, "early-lstm", intrinsics)
    output = tmp_path / "early-lstm.onnx"
    export_checkpoint(path, output, parity_steps=2)
    metadata = read_metadata(output)
    # A stand-in of the old layout: depth consumed directly, no depth_bytes input.
    nodes = [
        onnx.helper.make_node("Cast", ["depth"], ["depth_float"], to=onnx.TensorProto.FLOAT),
        onnx.helper.make_node("ReduceMean", ["depth_float"], ["mean"], keepdims=0),
        onnx.helper.make_node("Reshape", ["mean", "one"], ["steering"]),
    ]
    nodes += [onnx.helper.make_node("Identity", [s.input], [s.output]) for s in metadata.state]
    inputs = [onnx.helper.make_tensor_value_info("rgb", onnx.TensorProto.UINT8, [1, 240, 424, 3])]
    inputs.append(onnx.helper.make_tensor_value_info("depth", onnx.TensorProto.UINT16, [1, 240, 424]))
    inputs += [
        onnx.helper.make_tensor_value_info(s.input, onnx.TensorProto.FLOAT, s.shape) for s in metadata.state
    ]
    outputs = [onnx.helper.make_tensor_value_info("steering", onnx.TensorProto.FLOAT, [1])]
    outputs += [
        onnx.helper.make_tensor_value_info(s.output, onnx.TensorProto.FLOAT, s.shape) for s in metadata.state
    ]
    one = onnx.numpy_helper.from_array(np.array([1], np.int64), "one")
    graph = onnx.helper.make_graph(nodes, "old", inputs, outputs, [one])
    old = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    old.ir_version = 8
    old_metadata = dataclasses.replace(
        metadata, inputs=tuple(s for s in metadata.inputs if s.name != "depth_bytes")
    )
    old.metadata_props.add(key=METADATA_KEY, value=old_metadata.to_json())
    onnx.save(old, tmp_path / "old.onnx")
    policy = OnnxPolicy(tmp_path / "old.onnx")
    depth = np.full((240, 424), 1500, np.uint16)
    frameset = Frameset.of(np.zeros((240, 424, 3), np.uint8), depth, 1, 0.0)
    assert policy.step(frameset) == pytest.approx(1500.0)


def test_metadata_reader_and_a_step_do_not_import_torch(tmp_path, intrinsics):
    output = tmp_path / "model.onnx"
    export_checkpoint(checkpoint(tmp_path, "late-cfc", intrinsics), output, parity_steps=2)
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        import onnxruntime as ort
        from edge.metadata import read_metadata
        from edge.verify import verify_model
        meta = read_metadata({str(output)!r})
        session = ort.InferenceSession({str(output)!r}, providers=["CPUExecutionProvider"])
        feeds = {{"rgb": np.zeros((1, 240, 424, 3), np.uint8)}}
        feeds["depth"] = np.zeros((1, 240, 424), np.uint16)
        feeds["depth_bytes"] = np.zeros((1, 240, 848), np.uint8)
        feeds.update({{s.input: np.zeros(s.shape, np.float32) for s in meta.state}})
        steering = session.run(["steering"], feeds)[0]
        verify_model({str(output)!r})
        print(steering.shape, "torch" in sys.modules)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert result.stdout.split() == ["(1,)", "False"]


def run_cli(capsys, *args) -> tuple[int, str]:
    code = export_main([str(arg) for arg in args])
    captured = capsys.readouterr()
    return code, captured.err


def assert_one_line_error(code: int, err: str, fragment: str) -> None:
    assert code != 0
    assert err.startswith("edge-export: error: ") and err.count("\n") == 1, err
    assert fragment in err
    assert "Traceback" not in err


def test_cli_missing_checkpoint(tmp_path, capsys):
    code, err = run_cli(capsys, tmp_path / "none.pt", "-o", tmp_path / "m.onnx")
    assert_one_line_error(code, err, "none.pt: no such checkpoint file")


def test_cli_corrupt_checkpoint(tmp_path, capsys, intrinsics):
    path = checkpoint(tmp_path, "early-lstm", intrinsics)
    path.write_bytes(path.read_bytes()[:2000])
    code, err = run_cli(capsys, path, "-o", tmp_path / "m.onnx")
    assert_one_line_error(code, err, "not a readable checkpoint")
    assert not (tmp_path / "m.onnx").exists()


def test_cli_unknown_architecture(tmp_path, capsys, intrinsics):
    path = checkpoint(tmp_path, "early-lstm", intrinsics)
    payload = torch.load(path, weights_only=True)
    config = json.loads(payload["config"])
    config["architecture"] = "early-transformer"
    payload["config"] = json.dumps(config)
    torch.save(payload, path)
    code, err = run_cli(capsys, path, "-o", tmp_path / "m.onnx")
    assert_one_line_error(code, err, "unknown 'early-transformer'")


def test_cli_output_in_a_missing_directory(tmp_path, capsys, intrinsics):
    path = checkpoint(tmp_path, "rgb-lstm", intrinsics)
    code, err = run_cli(capsys, path, "-o", tmp_path / "no" / "such" / "m.onnx")
    assert_one_line_error(code, err, "does not exist")


def test_cli_opset_too_low_for_deform_conv(tmp_path, capsys, intrinsics):
    path = checkpoint(tmp_path, "dcn-lstm", intrinsics)
    code, err = run_cli(capsys, path, "-o", tmp_path / "m.onnx", "--opset", "18")
    assert_one_line_error(code, err, "opset 18 is too low for DeformConv")


def test_cli_verify_reports_a_file_without_metadata(tmp_path, capsys):
    plain = tmp_path / "plain.onnx"
    torch.onnx.export(torch.nn.Linear(2, 1), (torch.zeros(1, 2),), plain, dynamo=False, opset_version=19)
    code, err = run_cli(capsys, "--verify", plain)
    assert_one_line_error(code, err, "no 'edge' metadata")
    with pytest.raises(MetadataError):
        read_metadata(plain)


def test_cli_end_to_end_in_a_subprocess(tmp_path, intrinsics):
    path = checkpoint(tmp_path, "zacn-lrc", intrinsics)
    output = tmp_path / "zacn.onnx"
    command = [sys.executable, "-m", "export.cli", str(path), "-o", str(output), "--steps", "4"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "steering max abs diff" in result.stdout
    verify = subprocess.run(
        [sys.executable, "-m", "export.cli", "--verify", str(output)],
        capture_output=True,
        text=True,
    )
    assert verify.returncode == 0 and "zacn-lrc: metadata consistent" in verify.stdout
    broken = subprocess.run(
        [sys.executable, "-m", "export.cli", str(tmp_path / "x.pt"), "-o", str(output)],
        capture_output=True,
        text=True,
    )
    assert broken.returncode == 1 and "Traceback" not in broken.stderr


def test_frame_spec_that_does_not_fit_the_model_is_refused(tmp_path, intrinsics):
    spec = FrameSpec(raw_width=640, raw_height=480, downscale=4)  # gives 160×120, not 212×120
    path = checkpoint(tmp_path, "early-lstm", intrinsics, spec=spec)
    with pytest.raises(ExportError, match="give 160x120, but early-lstm takes 212x120"):
        export_checkpoint(path, tmp_path / "m.onnx")


def test_int8_export_reports_the_steering_error_and_keeps_metadata(tmp_path, capsys, intrinsics):
    path = checkpoint(tmp_path, "early-lstm", intrinsics)
    frames = list(synthetic_frames(HALF, 6, seed=9))
    calibration = tmp_path / "calibration.npz"
    np.savez(calibration, rgb=np.stack([f[0] for f in frames]), depth=np.stack([f[1] for f in frames]))
    code = export_main(
        [
            str(path),
            "-o",
            str(tmp_path / "m.onnx"),
            "--steps",
            "2",
            "--int8",
            "--calibration",
            str(calibration),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "int8 vs fp32 over 6 calibration frames: steering max abs error" in out
    int8 = tmp_path / "m.int8.onnx"
    metadata = read_metadata(int8)
    assert metadata.precision == "int8" and metadata.architecture == "early-lstm"
    verify_model(int8)


def test_int8_calibration_of_the_wrong_resolution_is_refused(tmp_path, capsys, intrinsics):
    path = checkpoint(tmp_path, "rgb-lstm", intrinsics)
    calibration = tmp_path / "calibration.npz"
    np.savez(calibration, rgb=np.zeros((2, 480, 848, 3), np.uint8))
    code, err = run_cli(
        capsys,
        path,
        "-o",
        tmp_path / "m.onnx",
        "--steps",
        "2",
        "--int8",
        "--calibration",
        calibration,
    )
    assert_one_line_error(code, err, "'rgb' is uint8[2, 480, 848, 3], the model takes uint8[N, 240, 424, 3]")


def optimized_ops(path, tmp_path) -> list[str]:
    """The node types onnxruntime runs for the model at `path`, after its graph optimizations."""
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return [node.op_type for node in onnx.load(options.optimized_model_filepath).graph.node]


def division_inputs(path, tmp_path) -> list[tuple[str, list[int]]]:
    """The name and first input's shape of each `Div` onnxruntime runs in one step of `path`."""
    options = ort.SessionOptions()
    options.enable_profiling, options.profile_file_prefix = True, str(tmp_path / "profile")
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    metadata = read_metadata(path)
    rgb, depth = next(synthetic_frames(metadata.frame, 1))
    feeds = {spec.input: np.zeros(spec.shape, np.float32) for spec in metadata.state}
    session.run(None, {**feeds, **frame_feeds(rgb, depth, {i.name for i in session.get_inputs()})})
    events = json.loads(Path(session.end_profiling()).read_text())
    return [
        (event["name"], next(iter(event["args"]["input_type_shape"][0].values())))
        for event in events
        if event.get("cat") == "Node" and event["args"].get("op_name") == "Div"
    ]


@pytest.mark.parametrize("spec", [dataclasses.replace(HALF, filter=f) for f in FILTERS], ids=FILTERS)
def test_the_network_scales_its_frames_batch_first(tmp_path, intrinsics, spec):
    """onnxruntime's layout optimizer moves its channels-last transposes into the preprocessing;
    once it left ZACN's input scaling on a [h, w, 1, 3] tensor, where a `Div` by 255 took
    0.5 ms instead of 0.04 (docs/benchmarks.md)."""
    path = tmp_path / "zacn.onnx"
    export_checkpoint(checkpoint(tmp_path, "zacn-lstm", intrinsics, spec=spec), path, parity_steps=2)
    network = [(name, shape) for name, shape in division_inputs(path, tmp_path) if "preprocess/" not in name]
    assert network and all(shape[0] == 1 for _, shape in network), network


@pytest.mark.parametrize("architecture, heads", [("early-lstm", 1), ("late-cfc", 2)])
def test_int8_runs_each_head_in_uint8_from_its_second_layer_to_its_last(
    tmp_path, intrinsics, architecture, heads
):
    """Layers 2–6 of every head become fused integer convolutions with nothing float between
    them; the first layer, which reads the scaled frames, stays float (quantized, it moved the
    scaling onto onnxruntime's channels-last layout and cost more than it saved)."""
    fp32, int8 = tmp_path / "m.onnx", tmp_path / "m.int8.onnx"
    export_checkpoint(checkpoint(tmp_path, architecture, intrinsics), fp32, parity_steps=2)
    frames = list(synthetic_frames(HALF, 4, seed=5))
    calibration = tmp_path / "calibration.npz"
    np.savez(calibration, rgb=np.stack([f[0] for f in frames]), depth=np.stack([f[1] for f in frames]))
    report = quantize_model(fp32, int8, calibration)
    ops = optimized_ops(int8, tmp_path)
    assert ops.count("QLinearConv") == 5 * heads
    assert ops.count("DequantizeLinear") == heads  # back to float once per head, after its last layer
    assert ops.count("Conv") == heads and "Relu" not in ops
    assert report.frames == 4 and report.steering_max_abs_error_rad < 1e-2


def test_int8_calibrates_on_recorded_episodes(tmp_path, capsys, intrinsics):
    first, _ = record_episode(tmp_path / "episodes", 5, seed=1)
    second, _ = record_episode(tmp_path / "episodes", 5, seed=2)
    path = checkpoint(tmp_path, "early-lstm", intrinsics)
    options = ["-o", str(tmp_path / "m.onnx"), "--steps", "2", "--int8", "--calibration"]
    code = export_main([str(path), *options, str(first), str(second)])
    assert code == 0 and "int8 vs fp32 over 10 calibration frames" in capsys.readouterr().out
    report = quantize_model(tmp_path / "m.onnx", tmp_path / "three.int8.onnx", [first, second], frames=3)
    assert report.frames == 6  # the first 3 of each
    verify_model(tmp_path / "three.int8.onnx")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"has_depth": False}, "recorded without depth; the model takes depth frames"),
        (
            {"depth_aligned_to_color": False},
            "depth unaligned in units of 1 mm, the model takes depth aligned to color in units of 1 mm",
        ),
        ({"format": "something else"}, "not a version 1 edge-episode"),
    ],
)
def test_int8_calibration_episode_that_does_not_match_the_model_is_refused(
    tmp_path, capsys, intrinsics, change, message
):
    episode, _ = record_episode(tmp_path / "episodes", 3, seed=1)
    meta_path = episode / "episode.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), **change}))
    path = checkpoint(tmp_path, "early-lstm", intrinsics)
    code, err = run_cli(
        capsys, path, "-o", tmp_path / "m.onnx", "--steps", "2", "--int8", "--calibration", episode
    )
    assert_one_line_error(code, err, message)
    assert not (tmp_path / "m.int8.onnx").exists()


def test_a_model_re_exports_from_its_own_weights(tmp_path, intrinsics, capsys):
    first, second = tmp_path / "first.onnx", tmp_path / "second.onnx"
    export_checkpoint(checkpoint(tmp_path, "early-ltc", intrinsics), first, parity_steps=2)
    assert export_main([str(first), "-o", str(second), "--steps", "4"]) == 0
    assert "wrote" in capsys.readouterr().out
    before, after = OnnxPolicy(first), OnnxPolicy(second)
    for index, (rgb, depth) in enumerate(synthetic_frames(HALF, 6, seed=3)):
        frameset = Frameset.of(rgb, depth, index, float(index))
        assert after.step(frameset) == pytest.approx(before.step(frameset), abs=1e-6)
    rebuilt = read_metadata(second).training["rebuilt_from"]
    assert rebuilt == {"file": "first.onnx", "checkpoint_sha256": read_metadata(first).checkpoint_sha256}


def test_re_exporting_a_file_whose_weights_were_folded_is_refused(tmp_path, capsys, intrinsics):
    """CfC's wired weights are exported as weight × sparsity mask, one constant: the weights
    themselves are not in the file, and the message says what to do."""
    model = tmp_path / "model.onnx"
    export_checkpoint(checkpoint(tmp_path, "rgb-cfc", intrinsics), model, parity_steps=2)
    assert export_main([str(model), "-o", str(tmp_path / "new.onnx")]) == 1
    error = capsys.readouterr().err
    assert "does not carry core.rnn.rnn_cell" in error and "re-export from the checkpoint" in error
    assert not (tmp_path / "new.onnx").exists()
