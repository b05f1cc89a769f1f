"""edge-run end to end in a subprocess: signals, no torch, recordings, telemetry, bad input."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from benchmarks.mock_devices import record
from edge.episodes import iter_chunks, read_episode_meta
from edge.preprocess import FrameSpec
from runtime.cli import main as run_main
from runtime.telemetry import read_telemetry

NEUTRAL = 0.5304
SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def edge_run(*args: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "runtime.cli", *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_car_within_150_ms(wire, exported_model, signum):
    process = edge_run(
        "--model",
        str(exported_model),
        "--port",
        wire.port,
        "--source",
        "synthetic",
        "--duty",
        "0.08",
    )
    try:
        assert wire.wait_for(lambda w: any(d > 0 for _, d in w.of("duty")), 30.0), process.stderr.read()
        time.sleep(0.3)
        sent_at = time.monotonic()
        process.send_signal(signum)
        out, err = process.communicate(timeout=10)
    finally:
        process.kill()
    assert process.returncode == 0, err
    assert wire.wait_for(lambda w: w.first_stop_after(sent_at, NEUTRAL) is not None, 2.0)
    stop_at = wire.first_stop_after(sent_at, NEUTRAL)
    assert stop_at is not None and stop_at - sent_at <= 0.150
    assert wire.wait_for(lambda w: w.ends_stopped(NEUTRAL), 2.0)
    assert f"stopped (signal {signal.Signals(signum).name})" in out


def test_the_loop_runs_without_importing_torch(wire, exported_model):
    script = (
        "import sys; from runtime.cli import main; "
        f"code = main(['--model', {str(exported_model)!r}, '--port', {wire.port!r}, "
        "'--source', 'synthetic', '--max-steps', '10']); "
        "print('torch loaded:', 'torch' in sys.modules); sys.exit(code)"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "torch loaded: False" in result.stdout


def test_replays_a_recording_records_episodes_and_writes_telemetry(tmp_path, wire, exported_model, capsys):
    bag = tmp_path / "drive.db3"
    sent = record(bag, SPEC, 20)
    telemetry = tmp_path / "log" / "telemetry.bin"
    code = run_main(
        ["--model", str(exported_model), "--port", wire.port, "--bag", str(bag),
         "--record", str(tmp_path / "episodes"), "--telemetry", str(telemetry)]
    )  # fmt: skip
    out = capsys.readouterr().out
    rows = read_telemetry(telemetry)
    frames = [int(number) for number in rows["frame_number"]]
    # librealsense's player now and then loses one frameset at an end of a short recording
    # (1 run in ~20 here): every other frame must come through, once, in order.
    assert (
        len(frames) >= 19 and frames == list(range(frames[0], frames[0] + len(frames))) and frames[-1] <= 20
    )
    assert code == 0 and f"stopped (end of recording) after {len(frames)} steps, 0 dropped frames" in out
    assert np.all(rows["infer_ms"] > 0) and np.all(np.isfinite(rows["steering_rad"]))
    assert list(rows["armed"]) == [0] * 5 + [1] * (len(frames) - 5)

    (episode,) = (tmp_path / "episodes").iterdir()
    meta = read_episode_meta(episode)
    assert meta["frames"] == len(frames) and meta["driver"] == "model" and meta["width"] == 424
    chunks = list(iter_chunks(episode))
    rgb = np.concatenate([chunk["rgb"] for chunk in chunks])
    assert np.array_equal(rgb[7], sent[frames[7] - 1][0])
    servo = np.concatenate([chunk["servo"] for chunk in chunks])
    assert servo == pytest.approx(rows["servo"], abs=1e-6)
    wire_servo = [value for _, value in wire.of("servo")]
    for value in servo:  # what the episode says was sent is what the wire saw
        assert min(abs(value - w) for w in wire_servo) < 1e-3


def run_and_capture(capsys, *args) -> tuple[int, str]:
    code = run_main([str(arg) for arg in args])
    return code, capsys.readouterr().err


def assert_refused(code, err, fragment, wire=None):
    assert code == 2
    assert err.startswith("edge-run: error: ") and err.count("\n") == 1, err
    assert fragment in err
    if wire is not None:
        time.sleep(0.05)
        assert wire.snapshot() == []  # the motor was never commanded


def test_wrong_model_path_is_refused(capsys, wire, tmp_path):
    code, err = run_and_capture(
        capsys, "--model", tmp_path / "none.onnx", "--port", wire.port, "--source", "synthetic"
    )
    assert_refused(code, err, "none.onnx: no such model file", wire)


def test_model_that_does_not_match_the_recording_is_refused(tmp_path, capsys, wire, exported_model):
    bag = tmp_path / "full.db3"
    record(bag, FrameSpec(), 3)  # 848×480, but the model takes 424×240
    code, err = run_and_capture(capsys, "--model", exported_model, "--port", wire.port, "--bag", bag)
    assert_refused(code, err, "takes 424x240 frames, but recording full.db3 delivers 848x480", wire)


def test_missing_serial_port_is_refused(capsys, exported_model):
    code, err = run_and_capture(
        capsys, "--model", exported_model, "--port", "/dev/no-vesc", "--source", "synthetic"
    )
    assert_refused(code, err, "VESC port /dev/no-vesc: cannot open")


def test_invalid_config_value_is_refused(tmp_path, capsys, wire, exported_model):
    config = tmp_path / "car.toml"
    config.write_text(f'[speed]\nduty = 1.5\n[vesc]\nport = "{wire.port}"\n')
    code, err = run_and_capture(
        capsys, "--config", config, "--model", exported_model, "--source", "synthetic"
    )
    assert_refused(code, err, "speed.duty = 1.5 is out of range; allowed -1.0 … 1.0", wire)
