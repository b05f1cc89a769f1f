"""Export: all 20 architectures to ONNX, parity with torch, metadata, verify, bad input."""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import onnxruntime as ort
import pytest
import torch

from edge.metadata import MetadataError, read_metadata
from edge.models import ARCHITECTURES, build_model, save_checkpoint
from edge.preprocess import FrameSpec, downscale_depth, downscale_rgb, lanczos_weights
from edge.synthetic_frames import synthetic_frames
from edge.verify import verify_model
from export.cli import main as export_main
from export.graph import LanczosColumnsUint8, Preprocess, lanczos_windows
from export.onnx_export import ExportError, export_checkpoint
from tests.support import hard_edges_image, pillow_lanczos

# Half the camera's resolution, downscaled 2× to the same 212×120 model input: the full
# preprocessing path at a quarter of the pixels, so that all 20 exports stay quick.
HALF = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def checkpoint(tmp_path, architecture, intrinsics, spec=HALF, **facts):
    torch.manual_seed(0)
    model = build_model(architecture, normalization="zscore", intrinsics=intrinsics)
    facts = {"frame_spec": spec.to_dict(), "steering_limits_rad": [-0.35, 0.35], **facts}
    return save_checkpoint(tmp_path / f"{architecture}.pt", model, facts=facts)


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
    assert inputs["state_h"] == ("tensor(float)", [1, 64])
    assert [item.name for item in session.get_outputs()] == [
        "steering",
        "next_state_h",
        "next_state_c",
    ]


def export_preprocess(spec: FrameSpec) -> ort.InferenceSession:
    module = Preprocess(spec, with_depth=True).eval()
    rgb = torch.zeros(1, spec.raw_height, spec.raw_width, 3, dtype=torch.uint8)
    depth = torch.zeros(1, spec.raw_height, spec.raw_width, dtype=torch.int32)
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (rgb, depth),
            buffer,
            dynamo=False,
            opset_version=19,
            input_names=["rgb", "depth"],
        )
    return ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("spec", [FrameSpec(), HALF], ids=["848x480-by-4", "424x240-by-2"])
def test_graph_preprocessing_matches_the_reference_and_pillow(spec):
    session = export_preprocess(spec)
    frames = list(synthetic_frames(spec, 3, seed=5))
    frames.append(
        (
            np.ascontiguousarray(hard_edges_image()[: spec.raw_height, : spec.raw_width]),
            frames[0][1],
        )
    )
    for rgb, depth in frames:
        graph_rgb, graph_depth = session.run(None, {"rgb": rgb[None], "depth": depth[None].astype(np.int32)})
        graph_rgb = graph_rgb[0].transpose(1, 2, 0)
        reference_rgb = downscale_rgb(rgb, spec.downscale).astype(np.float32)
        assert np.abs(graph_rgb - reference_rgb).max() <= 1
        assert np.abs(graph_depth[0, 0] - downscale_depth(depth, spec.downscale)).max() <= 1
        pillow = pillow_lanczos(rgb, spec.downscale).astype(np.float32)
        assert (np.abs(graph_rgb - pillow) <= 1).mean() >= 0.999


@pytest.mark.parametrize(("size", "factor", "group"), [(848, 4, 16), (240, 2, 20), (480, 3, 7)])
def test_lanczos_windows_hold_every_weight(size, factor, group):
    rebuilt = np.zeros((size // factor, size))
    for index, (first, end, weights) in enumerate(lanczos_windows(size, factor, group)):
        rebuilt[index * group : index * group + len(weights), first:end] = weights
    assert np.array_equal(rebuilt, lanczos_weights(size, size // factor))


def test_integer_horizontal_pass_is_the_float_filter_rounded():
    """The int8 hi/lo split of the weights (exported as MatMulInteger) loses < 0.02 levels:
    the 8-bit result is the float filter's, rounded, except within 0.02 of a half level."""
    rgb = np.concatenate([hard_edges_image(), next(synthetic_frames(FrameSpec(), 1, seed=2))[0]])
    rows = rgb.reshape(rgb.shape[0], -1)
    exact = np.tensordot(rgb.astype(np.float64), lanczos_weights(848, 212), axes=([1], [1]))
    exact = exact.transpose(0, 2, 1).reshape(rows.shape[0], -1)  # [rows, 212·3], channels last
    with torch.no_grad():
        ours = LanczosColumnsUint8(848, 4, 3)(torch.from_numpy(rows)).numpy().astype(int)
    expected = np.clip(np.rint(exact), 0, 255).astype(int)
    near_half = np.abs(np.abs(exact - np.floor(exact)) - 0.5) < 0.02
    assert np.array_equal(ours[~near_half], expected[~near_half])
    assert np.abs(ours - expected).max() <= 1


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
