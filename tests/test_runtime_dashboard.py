"""The dashboard: in a real browser (headless Chromium, driven by Playwright) against a running
edge-run, and against clients that misbehave."""

from __future__ import annotations

import ipaddress
import json
import shutil
import socket
import ssl
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from runtime.arming import Arming
from runtime.config import SpeedSettings, SteeringSettings
from runtime.control import Control
from runtime.dashboard import Dashboard, Preview
from runtime.errors import ConfigError
from runtime.frames import Frameset
from runtime.telemetry import Telemetry
from runtime.vesc import Vesc
from tests.support import STOP_WITHIN_S

TOKEN = "let-me-arm-now"
# A throwaway self-signed certificate for 127.0.0.1, for these tests only (openssl req -x509, EC P-256).
CERT, KEY = (str(Path(__file__).parent / "data" / f"dashboard-test-{part}.pem") for part in ("cert", "key"))
TRUST_CERT = ssl.create_default_context(cafile=CERT)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout, context=TRUST_CERT) as response:
        return response.status, response.read()


def post(url: str, body: dict, headers: dict | None = None) -> tuple[int, dict]:
    headers = {"Content-Type": "application/json", **(headers or {})}
    request = urllib.request.Request(url, json.dumps(body).encode(), headers)
    try:
        with urllib.request.urlopen(request, timeout=5, context=TRUST_CERT) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


def serve_dashboard(tls: tuple[str, str] | None = None, say=lambda *a: None):
    """A dashboard over a sink, a telemetry ring with rows, and one frameset to preview."""
    arming = Arming(require_person=True, warmup_steps=0)
    telemetry = Telemetry()
    for index in range(50):
        row = telemetry.row()
        row["frame_number"], row["steering_rad"], row["total_ms"] = index, 0.01 * index, 4.0
        telemetry.commit()
    preview = Preview()
    rgb = np.zeros((240, 424, 3), np.uint8)
    rgb[:, :212] = (200, 30, 30)
    depth = np.full((240, 424), 1500, np.uint16)
    preview.frameset = Frameset.of(rgb, depth, 1, 0.0)
    with Vesc(None, SteeringSettings(), SpeedSettings()) as vesc:
        control = Control(arming, vesc)
        board = Dashboard(f"127.0.0.1:{free_port()}", control, telemetry, preview, {"model": "m.onnx"},
                          token=TOKEN, say=say, tls=tls)  # fmt: skip
        with board:
            yield board


@pytest.fixture
def dashboard():
    yield from serve_dashboard()


@pytest.fixture
def https_dashboard():
    yield from serve_dashboard((CERT, KEY))


def test_the_page_state_and_previews_are_served(dashboard):
    status, page = get(dashboard.url)
    assert status == 200 and b'<button id="stop"' in page
    status, body = get(dashboard.url + "state?since=40")
    state = json.loads(body)
    assert (
        state["count"] == 50
        and len(state["series"]["steering"]) == 10
        and state["about"]["model"] == "m.onnx"
    )
    assert state["armed"] is False and state["state"].startswith("disarmed")
    for kind in ("rgb", "depth"):
        status, jpeg = get(dashboard.url + f"{kind}.jpg")
        assert status == 200 and jpeg[:2] == b"\xff\xd8"  # a JPEG


def test_arm_needs_the_token_and_an_allowed_network_and_stop_needs_nothing(dashboard):
    assert post(dashboard.url + "arm", {"token": "guess"}) == (
        403,
        {"ok": False, "message": "not armed: wrong ARM token"},
    )
    assert (
        dashboard.may_arm("192.168.1.20", TOKEN)
        == "ARM is not allowed from 192.168.1.20 (dashboard.arm_from)"
    )
    assert dashboard.may_arm("::ffff:127.0.0.1", TOKEN) == ""
    status, reply = post(dashboard.url + "stop", {})
    assert status == 200 and reply["ok"] and reply["state"].startswith("disarmed: STOP from the dashboard")


def raw(dashboard, request: bytes, timeout: float = 5.0, tls: bool = False) -> bytes:
    """What the dashboard answers `request` on a connection of its own (over TLS with `tls`)."""
    plain = socket.create_connection(("127.0.0.1", dashboard.port), timeout=timeout)
    with TRUST_CERT.wrap_socket(plain, server_hostname="127.0.0.1") if tls else plain as client:
        client.sendall(request)
        reply = b""
        while chunk := client.recv(65536):
            reply += chunk
        return reply


def test_stop_is_answered_with_128_idle_slow_and_busy_clients_connected(dashboard):
    hogs, threads_before = [], threading.active_count()
    try:
        for index in range(128):  # idle, and slowloris: a request that never ends
            hog = socket.create_connection(("127.0.0.1", dashboard.port))
            if index % 2:
                hog.sendall(b"GET /state HTTP/1.1\r\nHost: x\r\n")
            hogs.append(hog)
        for _ in range(24):  # more ARM bodies than the workers and their queue take
            hog = socket.create_connection(("127.0.0.1", dashboard.port))
            hog.sendall(b"POST /arm HTTP/1.1\r\nContent-Length: 1000\r\n\r\n{")
            hogs.append(hog)
        assert threading.active_count() - threads_before <= 4  # the workers; no thread a connection
        reply = raw(dashboard, b"POST /stop HTTP/1.1\r\nContent-Length: not-a-number\r\n\r\n")
    finally:
        for hog in hogs:
            hog.close()
    assert reply.startswith(b"HTTP/1.1 200 OK") and b'"message": "stopped"' in reply
    assert dashboard.control.vesc.last_stop_reason == "STOP from the dashboard"
    assert dashboard.stop_ms is not None and dashboard.stop_ms <= STOP_WITHIN_S * 1e3


def test_stop_acts_on_its_request_line_before_headers_or_body_arrive(dashboard):
    with socket.create_connection(("127.0.0.1", dashboard.port), timeout=5) as client:
        client.sendall(b"POST /stop HTTP/1.1\r\n")  # and nothing more
        assert client.recv(4096).startswith(b"HTTP/1.1 200 OK")
    assert dashboard.control.vesc.last_stop_reason == "STOP from the dashboard"


def test_malformed_requests_get_a_400_and_the_dashboard_goes_on(dashboard):
    assert raw(dashboard, b"POST /arm HTTP/1.1\r\nContent-Length: x\r\n\r\n").startswith(b"HTTP/1.1 400")
    assert raw(dashboard, b"\x16\x03\x01 garbage\r\n\r\n").startswith(b"HTTP/1.1 400")
    assert raw(dashboard, b"GET /state HTTP/1.1\r\n" + b"X: y\r\n" * 2000).startswith(b"HTTP/1.1 400")
    assert get(dashboard.url + "state")[0] == 200


def arm_request(dashboard, token: str, origin: str | None = None, host: str | None = None,
                content_type: str = "application/json") -> bytes:  # fmt: skip
    body = json.dumps({"token": token}).encode()
    headers = [f"Host: {host or f'127.0.0.1:{dashboard.port}'}", f"Content-Type: {content_type}",
               f"Content-Length: {len(body)}"] + ([f"Origin: {origin}"] if origin else [])  # fmt: skip
    return raw(dashboard, ("POST /arm HTTP/1.1\r\n" + "\r\n".join(headers) + "\r\n\r\n").encode() + body)


def test_arm_from_another_origin_a_rebound_name_or_a_simple_form_post_is_refused(dashboard):
    assert b"may not arm the car" in arm_request(dashboard, TOKEN, origin="http://evil.example")
    rebound = arm_request(dashboard, TOKEN, host=f"evil.example:{dashboard.port}")
    assert b"is not this dashboard's address" in rebound
    assert arm_request(dashboard, TOKEN, content_type="text/plain").startswith(b"HTTP/1.1 415")
    assert not dashboard.control.arming.armed
    same = arm_request(dashboard, TOKEN, origin=f"http://127.0.0.1:{dashboard.port}")
    assert same.startswith(b"HTTP/1.1 200")  # passed on to the arming rule (no loop here to arm)


def test_arm_guesses_are_limited(dashboard):
    for _ in range(5):
        assert b"wrong ARM token" in arm_request(dashboard, "guess")
    assert b"too many wrong ARM tokens" in arm_request(dashboard, TOKEN)  # even the right one, for now


def test_a_made_token_is_one_time_and_never_in_the_journal(tmp_path):
    said, token_file = [], tmp_path / "edge-run.dashboard-token"
    with Vesc(None, SteeringSettings(), SpeedSettings()) as vesc:
        control = Control(Arming(require_person=True, warmup_steps=0), vesc)
        board = Dashboard(f"127.0.0.1:{free_port()}", control, Telemetry(), Preview(), {}, say=said.append,
                          token_file=token_file)  # fmt: skip
        with board:
            first = token_file.read_text().strip()
            assert token_file.stat().st_mode & 0o777 == 0o600
            assert first and not any(first in line for line in said)
            assert arm_request(board, first).startswith(b"HTTP/1.1 200")  # passed on to the arming rule
            second = token_file.read_text().strip()
            assert second != first
            assert b"wrong ARM token" in arm_request(board, first)  # replayed
            assert not any(second in line for line in said)
        assert not token_file.exists()


def test_over_https_the_page_arm_and_stop_work_and_plain_http_is_turned_away(https_dashboard):
    board = https_dashboard
    assert board.url.startswith("https://127.0.0.1:")
    status, body = get(board.url + "state?since=40")
    assert status == 200 and json.loads(body)["count"] == 50
    assert get(board.url)[1].count(b'<button id="stop"') == 1  # the page, whole
    here = f"https://127.0.0.1:{board.port}"
    status, reply = post(board.url + "arm", {"token": TOKEN}, {"Origin": "http" + here[5:]})
    assert status == 403 and "may not arm the car" in reply["message"]  # the plain-HTTP origin
    assert post(board.url + "arm", {"token": "guess"}, {"Origin": here})[1]["message"] == (
        "not armed: wrong ARM token"
    )
    assert post(board.url + "arm", {"token": TOKEN}, {"Origin": here})[0] == 200  # on to the arming rule
    with socket.create_connection(("127.0.0.1", board.port), timeout=5) as client:
        client.sendall(b"POST /stop HTTP/1.1\r\n\r\n")  # in the clear: not TLS, dropped unread
        assert client.recv(4096) == b""
    assert board.control.vesc.last_stop_reason != "STOP from the dashboard"
    reply = raw(board, b"POST /stop HTTP/1.1\r\n", tls=True)
    assert reply.startswith(b"HTTP/1.1 200 OK") and b'"message": "stopped"' in reply
    assert board.control.vesc.last_stop_reason == "STOP from the dashboard"


def test_stop_over_https_is_answered_with_64_stalled_handshakes_connected(https_dashboard):
    hogs = []
    try:
        for index in range(64):  # connected and silent, or a TLS record that never ends
            hog = socket.create_connection(("127.0.0.1", https_dashboard.port))
            if index % 2:
                hog.sendall(b"\x16\x03\x01\x02\x00\x01")
            hogs.append(hog)
        reply = raw(https_dashboard, b"POST /stop HTTP/1.1\r\nContent-Length: not-a-number\r\n\r\n", tls=True)
    finally:
        for hog in hogs:
            hog.close()
    assert reply.startswith(b"HTTP/1.1 200 OK")
    assert https_dashboard.control.vesc.last_stop_reason == "STOP from the dashboard"
    assert https_dashboard.stop_ms is not None and https_dashboard.stop_ms <= STOP_WITHIN_S * 1e3


def test_a_fixed_token_needs_https_off_this_computer_and_is_a_password():
    from runtime.config import load_config

    fixed = {"dashboard.address": "0.0.0.0:8080", "dashboard.token": TOKEN}
    with pytest.raises(ConfigError, match="dashboard.token is fixed and the page on 0.0.0.0 is plain HTTP"):
        load_config(None, fixed)
    assert load_config(None, {**fixed, "dashboard.tls_cert": CERT, "dashboard.tls_key": KEY}).dashboard.tls
    assert load_config(None, {**fixed, "dashboard.address": "127.0.0.1:8080"}).dashboard.token == TOKEN
    assert load_config(None, {"dashboard.address": "0.0.0.0:8080"}).dashboard.token == ""  # one-time ones
    with pytest.raises(ConfigError, match="dashboard.token: at least 12 characters"):
        load_config(None, {**fixed, "dashboard.address": "8080", "dashboard.token": "1234"})
    with pytest.raises(ConfigError, match="tls_cert and dashboard.tls_key go together"):
        load_config(None, {"dashboard.tls_cert": CERT})


def test_a_missing_or_wrong_certificate_is_refused_in_one_line(tmp_path):
    from runtime.dashboard import tls_context

    with pytest.raises(ConfigError, match=f"dashboard.tls_cert: no file {tmp_path}/cert.pem"):
        tls_context(str(tmp_path / "cert.pem"), KEY)
    with pytest.raises(ConfigError, match="cannot use .* give a PEM certificate and its own private key"):
        tls_context(CERT, CERT)  # a certificate where its key should be
    (tmp_path / "garbage.pem").write_text("not a certificate")
    with pytest.raises(ConfigError, match="cannot use"):
        tls_context(str(tmp_path / "garbage.pem"), KEY)


def test_bad_addresses_and_networks_are_refused_by_name():
    from runtime.config import load_config

    with pytest.raises(ConfigError, match="dashboard.address = 'car:http'"):
        load_config(None, {"dashboard.address": "car:http"})
    with pytest.raises(ConfigError, match="dashboard.arm_from: 'wifi' is not a network"):
        load_config(None, {"dashboard.arm_from": ["wifi"]})


class EdgeRunWithDashboard:
    def __init__(self, tmp_path, wire, model):
        self.port = free_port()
        config = tmp_path / "car.toml"
        config.write_text(
            f'[safety]\ncontrol_socket = "{tmp_path / "control.sock"}"\n'
            f'[dashboard]\naddress = "127.0.0.1:{self.port}"\ntoken = "{TOKEN}"\n'
        )
        command = [sys.executable, "-m", "runtime.cli", "--config", str(config), "--model", str(model),
                   "--source", "synthetic", "--port", wire.port, "--duty", "0.08"]  # fmt: skip
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.url = f"http://127.0.0.1:{self.port}/"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                get(self.url + "state", timeout=1)
                return
            except OSError:
                time.sleep(0.2)
        raise AssertionError(self.finish())

    def finish(self) -> str:
        self.process.terminate()
        try:
            out, err = self.process.communicate(timeout=10)
        finally:
            self.process.kill()
        return out + err


def command_rate(wire, seconds: float = 1.0) -> float:
    before = len(wire.of("servo"))
    time.sleep(seconds)
    return (len(wire.of("servo")) - before) / seconds


@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="Debian's chromium (scripts/setup.sh installs it)"
)
def test_in_a_real_browser_frames_and_plots_update_stop_stops_arm_wants_the_token_and_lasts_with_the_page(
    tmp_path, wire, exported_model
):
    playwright = pytest.importorskip("playwright.sync_api")
    run = EdgeRunWithDashboard(tmp_path, wire, exported_model)
    try:
        with playwright.sync_playwright() as driver:
            browser = driver.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
            page = browser.new_page()
            page.goto(run.url)
            page.wait_for_function("document.getElementById('rgb').naturalWidth > 0", timeout=10000)
            page.wait_for_function("document.getElementById('depth').naturalWidth > 0", timeout=10000)
            first = page.evaluate("series.steering.length")
            page.wait_for_timeout(600)
            assert page.evaluate("series.steering.length") > first  # the plots scroll
            assert page.inner_text("#state") == "DISARMED"

            page.fill("#token", TOKEN)
            page.click("#arm")
            page.wait_for_function("document.getElementById('state').textContent === 'ARMED'", timeout=10000)
            assert wire.wait_for(lambda w: w.moving(), 5.0)
            held_from = time.monotonic()
            time.sleep(1.5)  # three leases: the page renews its ARM
            assert wire.duty_after(held_from) and all(duty > 0 for duty in wire.duty_after(held_from))
            pressed_at = time.monotonic()
            page.click("#stop")
            # Where the stop is decided: request read → zero duty written, measured by edge-run.
            # (The browser's own part varies with the machine's load: edge-bench times it.)
            assert wire.stop_delay(pressed_at) <= 2.0
            stop_ms = json.loads(get(run.url + "state")[1])["stop_ms"]
            assert stop_ms is not None and stop_ms <= STOP_WITHIN_S * 1e3
            page.wait_for_function(
                "document.getElementById('state').textContent === 'DISARMED'", timeout=5000
            )

            page.fill("#token", "")
            refused_at = time.monotonic()
            page.click("#arm")
            page.wait_for_function(
                "document.getElementById('message').textContent.includes('wrong ARM token')"
            )
            time.sleep(0.5)
            assert all(duty == 0 for duty in wire.duty_after(refused_at))
            page.screenshot(path=str(tmp_path / "dashboard.png"))

            page.fill("#token", TOKEN)  # armed again, then the page goes away: its lease lapses
            page.click("#arm")
            assert wire.wait_for(lambda w: any(duty > 0 for duty in w.duty_after(refused_at)), 10.0)
            closed_at = time.monotonic()
            page.close()
            assert wire.stop_delay(closed_at) <= 0.5 + STOP_WITHIN_S + 0.1  # the lease, and the last renewal
            assert "lapsed" in json.loads(get(run.url + "state")[1])["state"]
            browser.close()
    finally:
        output = run.finish()
    assert "dashboard on http://127.0.0.1" in output


def test_misbehaving_clients_change_neither_the_loop_rate_nor_the_cars_state(tmp_path, wire, exported_model):
    run = EdgeRunWithDashboard(tmp_path, wire, exported_model)
    sockets = []
    try:
        baseline = command_rate(wire)
        # slowloris: connections that send a header a byte at a time, and never finish
        for _ in range(8):
            slow = socket.create_connection(("127.0.0.1", run.port))
            slow.sendall(b"GET /state HTTP/1.1\r\nHost: x\r\n")
            sockets.append(slow)
        # garbage, and a client that hangs up halfway through a request
        for garbage in (
            b"\x00\xff\x16\x03\x01" * 200,
            b"POST /arm HTTP/1.1\r\nContent-Length: 999999\r\n\r\n{",
        ):
            with socket.create_connection(("127.0.0.1", run.port)) as rude:
                rude.sendall(garbage)
        half = socket.create_connection(("127.0.0.1", run.port))
        half.sendall(b"GET /rgb.jpg HTTP/1.1\r\n")
        half.close()
        # two browsers polling
        for _ in range(10):
            get(run.url + "state")
            get(run.url + "rgb.jpg")
        under_load = command_rate(wire)
        status, body = get(run.url + "state")
        assert status == 200 and json.loads(body)["armed"] is False and not wire.moving()
        # A dashboard that held the loop up would stop it; a loaded machine only slows both rates.
        assert under_load >= 0.5 * baseline and under_load > 10
        assert run.process.poll() is None  # a client that hangs up is no SIGPIPE for edge-run
    finally:
        for each in sockets:
            each.close()
        run.finish()


def connect_from(dashboard, source: str) -> socket.socket:
    """A connection from another address of the loopback network (127.0.0.0/8 is all lo)."""
    client = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    client.settimeout(5)
    client.bind((source, 0))
    client.connect(("127.0.0.1", dashboard.port))
    return client


def test_a_stop_client_that_connected_before_a_flood_is_answered_and_stops_the_car(dashboard):
    """It had not yet said POST /stop when 128 newer connections came: it was closed to make
    room (an empty reply, no stop)."""
    stopper = connect_from(dashboard, "127.0.0.1")
    flood = []
    try:
        for index in range(160):  # from 20 other addresses, 8 each and more
            flood.append(connect_from(dashboard, f"127.0.1.{index % 20 + 1}"))
        time.sleep(0.3)  # the server has taken them all in
        stopper.sendall(b"POST /stop HTTP/1.1\r\n\r\n")
        reply = stopper.recv(4096)
    finally:
        stopper.close()
        for client in flood:
            client.close()
    assert reply.startswith(b"HTTP/1.1 200 OK") and b'"message": "stopped"' in reply
    assert dashboard.control.vesc.last_stop_reason == "STOP from the dashboard"


def test_malformed_requests_are_refused_without_filling_the_journal():
    said = []
    for board in serve_dashboard(say=said.append):
        before = len(said)
        for index in range(20):
            garbage = (
                f"GET /state?since=²³¹{index} HTTP/1.1\r\nHost: 127.0.0.1:{board.port}\r\n\r\n".encode(),
                b"POST /arm HTTP/1.1\r\nContent-Length: \xb2\xb3\r\n\r\n",
                b"\x00\xff" * 50 + b"\r\n\r\n",
            )[index % 3]
            reply = raw(board, garbage)
            assert reply.startswith((b"HTTP/1.1 200", b"HTTP/1.1 400")), reply[:40]
        assert len(said) - before <= 2
        assert get(board.url + "state")[0] == 200


def test_the_state_holds_the_rows_asked_for_whatever_since_is(dashboard):
    for since in (0, 10, 37, 49, 50, 80):
        state = json.loads(get(dashboard.url + f"state?since={since}")[1])
        steering = state["series"]["steering"]
        assert state["count"] == 50 and len(steering) == max(50 - since, 0)
        assert steering == pytest.approx([0.01 * index for index in range(min(since, 50), 50)], abs=1e-4)


def test_nothing_is_read_by_a_page_that_calls_the_car_by_another_name(dashboard):
    """DNS rebinding: a page of evil.example, its name rebound to the car's address."""
    for path in ("/state", "/rgb.jpg", "/depth.jpg", "/"):
        reply = raw(dashboard, f"GET {path} HTTP/1.1\r\nHost: evil.example:{dashboard.port}\r\n\r\n".encode())
        assert reply.startswith(b"HTTP/1.1 403") and b"not this dashboard's address" in reply, path
    here = f"GET /state HTTP/1.1\r\nHost: 127.0.0.1:{dashboard.port}\r\n\r\n".encode()
    assert raw(dashboard, here).startswith(b"HTTP/1.1 200")


def test_arm_over_plain_http_comes_only_from_this_computer(dashboard):
    dashboard.arm_from = (ipaddress.ip_network("0.0.0.0/0"),)
    assert "plain HTTP only from this computer" in dashboard.may_arm("192.168.1.20", TOKEN)
    assert dashboard.may_arm("127.0.0.1", TOKEN) == ""


def test_the_page_holds_its_arm_by_renewing_the_lease_and_loses_it_when_it_stops(tmp_path):
    arming = Arming(require_person=True, warmup_steps=0, lease_ms=300)
    with Vesc(None, SteeringSettings(), SpeedSettings()) as vesc:
        board = Dashboard(f"127.0.0.1:{free_port()}", Control(arming, vesc), Telemetry(), Preview(), {},
                          token=TOKEN, say=lambda *a: None)  # fmt: skip
        with board:
            stepping = threading.Event()

            def loop():
                while not stepping.is_set():
                    arming.update(True, "", None, "")
                    time.sleep(0.01)

            threading.Thread(target=loop, daemon=True).start()
            try:
                reply = json.loads(arm_request(board, TOKEN).split(b"\r\n\r\n", 1)[1])
                assert reply["ok"] and reply["lease"]
                for _ in range(8):  # 0.8 s: longer than the lease, renewed
                    time.sleep(0.1)
                    assert post(board.url + "renew", {"lease": reply["lease"]})[1]["ok"]
                assert arming.armed
                assert not post(board.url + "renew", {"lease": "guessed"})[1]["ok"]
                time.sleep(0.5)  # silence
                assert not arming.armed and "lapsed" in arming.status
                assert not post(board.url + "renew", {"lease": reply["lease"]})[1]["ok"]
            finally:
                stepping.set()


def test_the_token_file_replaces_a_planted_link_and_never_writes_through_it(tmp_path):
    from runtime.dashboard import _write_private

    target = tmp_path / "elsewhere"
    target.write_text("keep me")
    token_file = tmp_path / "edge-run.dashboard-token"
    token_file.symlink_to(target)
    planted = tmp_path / "edge-run.new"  # where a fixed name for the new file would have been
    planted.symlink_to(target)
    _write_private(token_file, "secret\n")
    assert target.read_text() == "keep me"
    assert not token_file.is_symlink() and token_file.read_text() == "secret\n"
    assert token_file.stat().st_mode & 0o777 == 0o600
    left = sorted(path.name for path in tmp_path.iterdir())
    assert left == sorted(["elsewhere", planted.name, token_file.name])  # no temporary file left
