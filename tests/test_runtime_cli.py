"""edge-run end to end: every way the process ends or hangs, watched on a pseudo-terminal VESC
decoded from the raw bytes; who may arm it; sources that are not the car's camera; bad input."""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from benchmarks.mock_devices import record
from edge.episodes import iter_chunks, read_episode_meta
from edge.preprocess import FrameSpec
from runtime.cli import main as run_main
from runtime.control import ArmHold, ask
from runtime.telemetry import read_telemetry
from runtime.versions import cpu
from tests.support import assert_stopped_for_good

SPEC = FrameSpec(raw_width=424, raw_height=240, downscale=2)


def config_file(tmp_path, **sections) -> str:
    """A car.toml with the given `{section: {key: value}}`."""
    lines = []
    for section, values in sections.items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(
                f"{key} = {value!r}".replace("'", '"').replace("True", "true").replace("False", "false")
            )
    path = tmp_path / "car.toml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


class EdgeRun:
    """`edge-run --source synthetic` on the wire's port, in its own process, with a person's
    control socket."""

    def __init__(self, tmp_path, wire, model, require_arm=True, **settings):
        self.socket = tmp_path / "control.sock"
        safety = {"require_arm": require_arm, "control_socket": str(self.socket)}
        self.config = config_file(tmp_path, safety=safety, **settings)
        self.command = [sys.executable, "-m", "runtime.cli", "--config", self.config, "--model", str(model),
                        "--port", wire.port, "--source", "synthetic", "--duty", "0.08"]  # fmt: skip
        self.wire = wire
        self.holds: list[ArmHold] = []
        self.start()

    def start(self):
        self.process = subprocess.Popen(
            self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )

    def arm(self, within_s: float = 30.0) -> float:
        """Asks to arm until the car moves (the model warms up first), and holds the ARM (as
        `edge-run arm` does) until `finish`; the time it moved."""
        deadline = time.monotonic() + within_s
        while time.monotonic() < deadline:
            assert self.process.poll() is None, self.process.communicate()
            try:
                self.holds.append(ArmHold(self.socket).__enter__())
                if self.holds[-1].armed:
                    break
            except Exception:  # noqa: BLE001 - not listening yet
                pass
            time.sleep(0.1)
        armed_at = time.monotonic()
        assert self.wire.wait_for(lambda w: any(duty > 0 for duty in w.duty_after(armed_at - 0.1)), 5.0)
        return armed_at

    def finish(self, timeout_s: float = 10.0) -> tuple[int, str, str]:
        for hold in self.holds:
            hold.__exit__()
        try:
            out, err = self.process.communicate(timeout=timeout_s)
        finally:
            self.process.kill()
        return self.process.returncode, out, err


@pytest.mark.parametrize(
    "signum",
    [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT, signal.SIGABRT, signal.SIGUSR1,
     signal.SIGUSR2, signal.SIGALRM, signal.SIGPIPE],
)  # fmt: skip
def test_every_signal_stops_the_car_within_150_ms_and_for_good(tmp_path, wire, exported_model, signum):
    run = EdgeRun(tmp_path, wire, exported_model)
    run.arm()
    time.sleep(0.2)
    sent_at = time.monotonic()
    run.process.send_signal(signum)
    code, out, err = run.finish()
    assert_stopped_for_good(wire, sent_at)
    assert code == (0 if signum in (signal.SIGTERM, signal.SIGINT) else 1), err
    assert f"stopped (signal {signal.Signals(signum).name})" in out


@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_the_guard_stops_the_car_when_edge_run_dies_or_freezes(tmp_path, wire, exported_model, how):
    run = EdgeRun(tmp_path, wire, exported_model)
    run.arm()
    time.sleep(0.2)
    event_at = time.monotonic()
    run.process.send_signal(getattr(signal, how))
    try:
        # Killed: the guard's pipe ends. Frozen: its heartbeat goes stale (safety.stale_ms 100).
        assert_stopped_for_good(wire, event_at)
        if how == "SIGSTOP":
            run.process.send_signal(signal.SIGCONT)  # edge-run wakes up: it must not drive on
            time.sleep(1.0)
            assert_stopped_for_good(wire, event_at)
            assert ask(run.socket, "status")["state"].startswith("disarmed: ")
            run.arm()  # until a person arms again
    finally:
        run.process.send_signal(signal.SIGCONT)
        run.process.terminate()
        run.finish()


def arm_command(run: EdgeRun, wire, within_s: float = 30.0) -> tuple[subprocess.Popen, float]:
    """`edge-run arm`, run until the car drives (asked again while edge-run warms up); the
    command, still running (it holds the ARM), and when the car moved."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        asked_at = time.monotonic()
        holder = subprocess.Popen([sys.executable, "-m", "runtime.cli", "arm", "--socket", str(run.socket)],
                                  stdout=subprocess.PIPE, text=True)  # fmt: skip
        if wire.wait_for(lambda w, since=asked_at: any(duty > 0 for duty in w.duty_after(since)), 2.0):
            return holder, asked_at
        holder.kill()
        holder.wait()
    raise AssertionError("edge-run arm never armed the car")


def test_a_restarted_edge_run_waits_for_a_person_and_edge_run_arm_arms_it_while_it_runs(
    tmp_path, wire, exported_model
):
    run = EdgeRun(tmp_path, wire, exported_model)
    run.arm()
    run.process.kill()
    run.finish()
    restarted_at = time.monotonic()
    run.start()  # as systemd would, after a failure
    try:
        time.sleep(4.0)  # long enough to load, warm up and, before, drive
        assert (
            ask(run.socket, "status")["state"]
            == "disarmed: not armed yet; arm with edge-run arm (or the dashboard)"
        )
        assert all(duty == 0 for duty in wire.duty_after(restarted_at))
        holder, _ = arm_command(run, wire)
        time.sleep(1.0)  # armed for longer than a lease: it renews
        assert ask(run.socket, "status")["armed"]
        ended_at = time.monotonic()
        holder.send_signal(signal.SIGINT)  # Ctrl-C
        out, _ = holder.communicate(timeout=10)
        assert holder.returncode == 0 and "armed by the control channel" in out and "Ctrl-C" in out, out
        assert_stopped_for_good(wire, ended_at)
        assert "edge-run arm ended" in ask(run.socket, "status")["state"]
    finally:
        run.process.terminate()
        run.finish()


def test_an_edge_run_arm_that_falls_silent_disarms_the_car_within_its_lease(tmp_path, wire, exported_model):
    """The operator's link is gone but its connection stays open (a frozen laptop, a dead
    Wi-Fi without a reset): silence for safety.arm_lease_ms disarms."""
    run = EdgeRun(tmp_path, wire, exported_model)
    try:
        holder, _ = arm_command(run, wire)
        silent_at = time.monotonic()
        holder.send_signal(signal.SIGSTOP)
        assert wire.stop_delay(silent_at, within_s=3.0) <= 0.500 + 0.150
        assert all(duty == 0 for duty in wire.duty_after_stop(silent_at))
        assert "lapsed: no renewal for" in ask(run.socket, "status")["state"]
        holder.send_signal(signal.SIGCONT)  # it wakes up: the lapsed lease is not taken up again
        time.sleep(0.5)
        assert all(duty == 0 for duty in wire.duty_after_stop(silent_at))
        assert holder.wait(timeout=10) == 1
    finally:
        run.process.terminate()
        run.finish()


def test_a_vanished_port_that_comes_back_starts_with_a_stop_and_waits_for_a_person(
    tmp_path, wire, exported_model
):
    run = EdgeRun(tmp_path, wire, exported_model)
    run.arm()
    wire.vanish()  # the USB cable is pulled while driving
    time.sleep(0.5)
    back_at = time.monotonic()
    wire.replug()
    try:
        assert wire.wait_for(lambda w: w.of("duty") and w.of("duty")[-1][0] > back_at, 5.0)  # reconnected
        time.sleep(0.5)
        first = [kind for when, kind, _ in wire.messages if when > back_at][:2]
        assert first == ["duty", "servo"] and wire.first_stop_after(back_at) is not None
        assert all(duty == 0 for duty in wire.duty_after(back_at))
        assert "VESC port" in ask(run.socket, "status")["state"]
    finally:
        run.process.terminate()
        run.finish()


def test_a_control_client_that_hangs_up_does_not_stop_edge_run(tmp_path, wire, exported_model):
    run = EdgeRun(tmp_path, wire, exported_model)
    try:
        run.arm()
        for _ in range(5):  # ask, and leave before the answer
            client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            client.connect(str(run.socket))
            client.sendall(b"status\n")
            client.close()
        time.sleep(0.5)
        assert run.process.poll() is None and ask(run.socket, "status")["armed"]
    finally:
        run.process.terminate()
        run.finish()


def test_the_loop_runs_without_importing_torch(wire, exported_model, tmp_path):
    script = (
        "import sys; from runtime.cli import main; "
        f"code = main(['--model', {str(exported_model)!r}, '--source', 'synthetic', '--max-steps', '10']); "
        "print('torch loaded:', 'torch' in sys.modules); sys.exit(code)"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "torch loaded: False" in result.stdout


def no_serial_port(monkeypatch):
    opened = []
    monkeypatch.setattr(serial, "Serial", lambda *args, **kwargs: opened.append(args) or 1 / 0)
    return opened


def test_recordings_and_synthetic_frames_command_no_serial_port_unless_one_is_named(
    tmp_path, wire, exported_model, capsys, monkeypatch
):
    bag = tmp_path / "drive.db3"
    record(bag, SPEC, 10)
    opened = no_serial_port(monkeypatch)
    for source in (["--bag", str(bag)], ["--source", "synthetic", "--max-steps", "10"]):
        code = run_main(["--model", str(exported_model), *source])
        out = capsys.readouterr().out
        assert code == 0 and "no VESC: commands recorded, not sent" in out
    assert opened == [] and wire.messages == []


def test_replays_a_recording_records_episodes_and_writes_telemetry(tmp_path, wire, exported_model, capsys):
    bag = tmp_path / "drive.db3"
    sent = record(bag, SPEC, 20)
    telemetry = tmp_path / "log" / "telemetry.bin"
    config = config_file(tmp_path, safety={"require_arm": False})
    code = run_main(
        ["--config", config, "--model", str(exported_model), "--port", wire.port, "--bag", str(bag),
         "--record", str(tmp_path / "episodes"), "--telemetry", str(telemetry)]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert "WARNING: driving the VESC on" in captured.err  # a recording, not the scene
    rows = read_telemetry(telemetry)
    frames = [int(number) for number in rows["frame_number"]]
    # librealsense's player often loses the first framesets of a recording (it starts in real
    # time; tests/test_runtime_realsense.py): every frame after it must come through, in order.
    assert frames[0] <= 4 and frames == list(range(frames[0], 21))
    assert (
        code == 0
        and f"stopped (end of recording) after {len(frames)} steps, 0 dropped frames" in captured.out
    )
    assert np.all(rows["infer_ms"] > 0) and np.all(np.isfinite(rows["steering_rad"]))
    assert list(rows["armed"]) == [0] * 5 + [1] * (len(frames) - 5)
    assert np.all(rows["vesc_voltage_v"][10:] == pytest.approx(12.0))  # the VESC's replies, read back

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


def test_a_final_stop_that_does_not_reach_the_vesc_fails_the_run(tmp_path, wire, exported_model, capsys):
    config = config_file(tmp_path, safety={"require_arm": False})
    args = ["--config", config, "--model", str(exported_model), "--port", wire.port, "--source", "synthetic"]
    threading.Timer(1.0, wire.vanish).start()  # the cable goes, and does not come back
    code = run_main([*args, "--max-steps", "60"])
    err = capsys.readouterr().err
    assert code == 1 and "the final stop did not reach VESC" in err


def run_and_capture(capsys, *args) -> tuple[int, str]:
    code = run_main([str(arg) for arg in args])
    return code, capsys.readouterr().err


def assert_refused(code, err, fragment, wire=None):
    assert code == 2
    assert err.startswith("edge-run: error: ") and err.count("\n") == 1, err
    assert fragment in err
    if wire is not None:
        time.sleep(0.05)
        assert not wire.moving() and len(wire.of("duty")) <= 2  # at most the opening stop


def test_wrong_model_path_is_refused(capsys, wire, tmp_path):
    code, err = run_and_capture(
        capsys, "--model", tmp_path / "none.onnx", "--port", wire.port, "--source", "synthetic"
    )
    assert_refused(code, err, "none.onnx: no such model file", wire)
    assert wire.messages == []


def test_model_that_does_not_match_the_recording_is_refused(tmp_path, capsys, wire, exported_model):
    bag = tmp_path / "full.db3"
    record(bag, FrameSpec(), 3)  # 848×480, but the model takes 424×240
    code, err = run_and_capture(capsys, "--model", exported_model, "--port", wire.port, "--bag", bag)
    assert_refused(code, err, "takes 424x240 frames, but recording full.db3 delivers 848x480", wire)
    assert wire.messages == []


def test_missing_serial_port_is_refused(capsys, exported_model):
    code, err = run_and_capture(
        capsys, "--model", exported_model, "--port", "/dev/no-vesc", "--source", "synthetic"
    )
    assert_refused(code, err, "VESC port /dev/no-vesc: cannot open")


def test_invalid_config_value_is_refused(tmp_path, capsys, wire, exported_model):
    config = tmp_path / "car.toml"
    config.write_text(f'[speed]\nduty = 0.5\n[vesc]\nport = "{wire.port}"\n')
    code, err = run_and_capture(
        capsys, "--config", config, "--model", exported_model, "--source", "synthetic"
    )
    assert_refused(
        code, err, "speed.duty = 0.5 is out of range; allowed 0 … 0.2 (set by safety.max_duty", wire
    )


def test_a_car_that_arms_itself_is_refused_on_a_real_port(tmp_path, capsys, exported_model):
    config = config_file(tmp_path, safety={"require_arm": False})
    code, err = run_and_capture(
        capsys, "--config", config, "--model", exported_model, "--source", "synthetic", "--port", "/dev/null"
    )
    assert_refused(code, err, "safety.require_arm = false is for the simulator and benchmarks only")


def test_version_names_what_matters_on_the_car(capsys):
    assert run_main(["--version"]) == 0
    out = capsys.readouterr().out
    for name in ("edge-drive", "onnxruntime", "pyrealsense2", "pyvesc", "numpy"):
        assert f"\n{name} " in "\n" + out
    assert f"\ncpu {cpu()['model']} ({cpu()['cpu_class']}: " in "\n" + out  # speed depends on it


def test_depth_is_aligned_for_models_that_read_it_and_for_recordings_only():
    from types import SimpleNamespace

    from runtime.cli import aligns_depth, make_source
    from runtime.config import load_config
    from runtime.gamepad import HumanDriver

    aligned, unaligned = FrameSpec(), FrameSpec(depth_aligned_to_color=False)
    rgb, rgbd = SimpleNamespace(uses_depth=False), SimpleNamespace(uses_depth=True)
    person = HumanDriver(SimpleNamespace(limits_rad=(-0.263, 0.313)))
    plain, recording = load_config(), load_config(None, {"output.record": "/tmp/episodes"})
    assert aligns_depth(plain, rgbd, aligned) and aligns_depth(plain, person, aligned)
    assert not aligns_depth(plain, rgb, aligned)  # an RGB model: the alignment is wasted work
    assert aligns_depth(recording, rgb, aligned)  # but a recording is training data
    assert not aligns_depth(plain, rgbd, unaligned)
    assert make_source(plain, aligned, align=False)._align is None
    assert make_source(plain, aligned, align=True)._align is not None


def test_stop_vesc_writes_the_stop_to_the_port_itself(wire, capsys):
    """systemd's ExecStopPost: after the unit's last process, killed by whatever, the stop."""
    since = time.monotonic()
    assert run_main(["stop", "--vesc", "--port", wire.port]) == 0
    assert "zero duty and the neutral servo written to" in capsys.readouterr().out
    assert wire.wait_for(lambda w: w.first_stop_after(since) is not None, 2.0) and wire.ends_stopped()


def test_the_unit_stops_the_vesc_after_its_last_process_and_keeps_the_oom_killer_away():
    unit = (Path(__file__).resolve().parent.parent / "runtime/deploy/edge-run.service").read_text()
    lines = [line.strip() for line in unit.splitlines() if not line.lstrip().startswith("#")]
    # "+": as root, who passes the TIOCEXCL that any process still holding the tty keeps alive
    assert any(line.startswith("ExecStopPost=+") and line.endswith("stop --vesc --config /etc/edge/car.toml")
               for line in lines)  # fmt: skip
    assert "ManagedOOMPreference=avoid" in lines and "OOMScoreAdjust=-900" in lines


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_unit_stays_safe_by_systemd_analyze_security():
    unit = Path(__file__).resolve().parent.parent / "runtime/deploy/edge-run.service"
    report = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                            capture_output=True, text=True, timeout=60).stdout  # fmt: skip
    exposure = float(report.split("Overall exposure level for edge-run.service:")[1].split()[0])
    assert exposure <= 1.0, report


@pytest.mark.parametrize(
    "broken",
    [
        '[vesc]\nport = "PORT"\n[speed]\nduty = 5.0\n[safety]\nmax_duty = "fast"\n',  # refused by load_config
        '[vesc]\nport = "PORT"\nbaud = "fast"\n[steering]\nservo_offset = 7\n',  # unusable values
        "this is = not [ toml\n",  # no TOML at all: the port from --port
    ],
)
def test_the_final_stop_goes_out_whatever_the_config_became(tmp_path, wire, capsys, broken):
    """car.toml edited into an invalid state while driving: systemd's ExecStopPost must stop anyway."""
    config = tmp_path / "car.toml"
    config.write_text(broken.replace("PORT", wire.port))
    since = time.monotonic()
    port = [] if "PORT" in broken else ["--port", wire.port]
    assert run_main(["stop", "--vesc", "--config", str(config), *port]) == 0
    assert wire.wait_for(lambda w: w.first_stop_after(since) is not None, 2.0) and wire.ends_stopped()
    assert "warning" in capsys.readouterr().err or "safety" in broken
