"""The control channel: a Unix socket only edge-run's user and group may open; STOP at once,
ARM through the arming rule, STATUS for people."""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from runtime.arming import Arming
from runtime.config import SpeedSettings, SteeringSettings
from runtime.control import Control, ControlServer, ask
from runtime.errors import ConfigError
from runtime.vesc import Vesc


class Stepping:
    """The loop's side of the arming rule, stepping in a thread until stopped."""

    def __init__(self, arming: Arming):
        self.arming, self.running = arming, True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while self.running:
            self.arming.update(True, "", None, "")
            time.sleep(0.005)


@pytest.fixture
def channel(tmp_path, wire):
    arming = Arming(require_person=True, warmup_steps=2)
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1)) as vesc:
        path = tmp_path / "run" / "control.sock"
        with ControlServer(path, Control(arming, vesc)):
            stepping = Stepping(arming)
            yield path, arming, vesc
            stepping.running = False


def test_the_socket_is_for_its_user_and_group_only(channel):
    path, _, _ = channel
    mode = stat.S_IMODE(os.stat(path).st_mode)
    assert stat.S_ISSOCK(os.stat(path).st_mode) and mode & 0o007 == 0 and mode & 0o660 == 0o660


def test_arm_then_stop_and_the_stop_is_on_the_wire_before_the_reply(channel, wire):
    path, arming, vesc = channel
    time.sleep(0.05)  # the model is warm
    reply = ask(path, "arm")
    assert reply["ok"] and reply["armed"] and reply["message"] == "armed by the control channel"
    asked_at = time.monotonic()
    reply = ask(path, "stop")
    answered_at = time.monotonic()
    assert reply["ok"] and vesc.last_stop_reason == "STOP from the control channel"
    assert wire.wait_for(lambda w: w.first_stop_after(asked_at) is not None, 1.0)
    assert wire.first_stop_after(asked_at) <= answered_at + 0.02  # written before the reply
    status = ask(path, "status")
    assert status["ok"] and status["state"].startswith("disarmed: STOP from the control channel")


def test_unknown_requests_are_answered_not_obeyed(channel):
    path, arming, _ = channel
    assert ask(path, "launch") == {"ok": False, "message": "unknown request 'launch'; ask arm, stop, status"}
    assert not arming.armed


def test_a_second_edge_run_on_the_same_socket_is_refused_and_a_stale_one_replaced(channel, tmp_path):
    path, arming, vesc = channel
    with pytest.raises(ConfigError, match="another edge-run is running"):
        ControlServer(path, Control(arming, vesc)).__enter__()
    stale = tmp_path / "stale.sock"
    left_behind = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    left_behind.bind(str(stale))
    left_behind.close()  # an edge-run that was killed leaves its socket file
    with ControlServer(stale, Control(arming, vesc)):
        assert ask(stale, "status")["ok"]
    assert not stale.exists()


def test_the_client_says_when_no_edge_run_is_there(tmp_path):
    with pytest.raises(ConfigError, match="no edge-run is running here"):
        ask(tmp_path / "none.sock", "status")


def test_stop_is_acted_on_when_no_thread_can_be_started(channel, wire, monkeypatch):
    """Under the unit's TasksMax a thread per connection would not start: STOP needs none."""
    path, arming, vesc = channel

    def no_thread(self):
        raise RuntimeError("can't start new thread")

    monkeypatch.setattr(threading.Thread, "start", no_thread)
    asked_at = time.monotonic()
    reply = ask(path, "stop")
    assert reply["ok"] and vesc.last_stop_reason == "STOP from the control channel"
    assert wire.wait_for(lambda w: w.first_stop_after(asked_at) is not None, 1.0)
    refused = ask(path, "arm")
    assert not refused["ok"] and "cannot start a thread" in refused["message"]


def test_the_channel_outlives_failing_accepts(tmp_path, wire):
    """Out of descriptors (EMFILE) or tasks, accept fails for a while: the channel must go on."""
    arming = Arming(require_person=True, warmup_steps=0)
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1)) as vesc:
        server = ControlServer(tmp_path / "control.sock", Control(arming, vesc))
        failures = {"left": 5}

        class Flaky(socket.socket):
            def accept(self):
                if failures["left"]:
                    failures["left"] -= 1
                    raise OSError(24, "Too many open files")
                return super().accept()

        real_socket = socket.socket

        def make(*args, **kwargs):
            return (Flaky if args[:1] == (socket.AF_UNIX,) else real_socket)(*args, **kwargs)

        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(socket, "socket", make)
            server.__enter__()
        try:
            deadline = time.monotonic() + 5
            while failures["left"] and time.monotonic() < deadline:
                try:
                    ask(server.path, "status")
                except ConfigError:
                    time.sleep(0.05)
            assert failures["left"] == 0
            assert ask(server.path, "stop")["ok"] and vesc.last_stop_reason == "STOP from the control channel"
        finally:
            server.__exit__()


@pytest.mark.skipif(os.getuid() != 0, reason="switching to another user needs root (CI runs as root)")
def test_arm_is_refused_to_another_user_who_may_still_stop(wire):
    arming = Arming(require_person=True, warmup_steps=0)
    directory = Path(tempfile.mkdtemp(prefix="edge-control-"))
    directory.chmod(0o755)
    path = directory / "control.sock"
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1)) as vesc:
        with ControlServer(path, Control(arming, vesc)):
            stepping = Stepping(arming)
            os.chmod(path, 0o666)  # let another user reach the socket at all: the check is edge-run's own

            def as_nobody(request: str) -> dict:
                script = ("import os, json, sys; from runtime.control import ask; os.setgid(65534); "
                          "os.setuid(65534); print(json.dumps(ask(sys.argv[1], sys.argv[2])))")  # fmt: skip
                root = Path(__file__).resolve().parent.parent
                done = subprocess.run([sys.executable, "-c", script, str(path), request], capture_output=True,
                                      text=True, timeout=30, cwd=root)  # fmt: skip
                assert done.returncode == 0, done.stderr
                return json.loads(done.stdout)

            try:
                time.sleep(0.05)
                refused = as_nobody("arm")
                assert not refused["ok"] and "not uid 65534" in refused["message"] and not arming.armed
                assert as_nobody("stop")["ok"] and vesc.last_stop_reason == "STOP from the control channel"
            finally:
                stepping.running = False
    directory.rmdir()


def test_an_arm_lasts_while_its_connection_renews_it_and_ends_with_it(tmp_path, wire):
    from runtime.control import ArmHold

    arming = Arming(require_person=True, warmup_steps=0, lease_ms=300)
    with Vesc(wire.port, SteeringSettings(), SpeedSettings(duty=0.1)) as vesc:
        with ControlServer(tmp_path / "control.sock", Control(arming, vesc)) as server:
            stepping = Stepping(arming)
            try:
                with ArmHold(server.path) as hold:
                    assert hold.armed and hold.reply["message"] == "armed by the control channel"
                    time.sleep(1.0)  # three leases
                    assert arming.armed and hold.armed
                deadline = time.monotonic() + 1
                while arming.armed and time.monotonic() < deadline:
                    time.sleep(0.01)
                assert not arming.armed and "edge-run arm ended" in arming.status
            finally:
                stepping.running = False
