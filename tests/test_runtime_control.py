"""The control channel: a Unix socket only edge-run's user and group may open; STOP at once,
ARM through the arming rule, STATUS for people."""

from __future__ import annotations

import os
import socket
import stat
import threading
import time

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
