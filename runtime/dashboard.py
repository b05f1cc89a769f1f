"""`edge-run --dashboard [HOST:]PORT`: a web page served by edge-run itself, to watch the car and
stop it from a laptop or phone next to the track.

The page (`dashboard.html`, no build step) shows the camera's RGB and a colour-mapped depth
view, steering / duty / end-to-end latency / drops as scrolling plots, whether the car is armed
and why (not), the VESC's voltage, faults and ERPM, the model, the last stop. STOP always works
and needs nothing; ARM needs the token printed at start (or `dashboard.token`) and a client in
`dashboard.arm_from`; both go through `runtime.control.Control`, the one arming rule.

It stays out of the loop's way: the loop hands over the newest frameset by reference (frames are
immutable; no copy on the loop's thread) and the telemetry ring is read here, committed rows
only, without a lock; previews are made here, a few a second, only while someone watches. The
standard library's threading HTTP server answers short requests (the page polls); each
connection gets a few seconds and there are at most `MAX_CLIENTS` at once, so a slow or
garbage client cannot take it, nor the car, down.
"""

from __future__ import annotations

import hmac
import io
import ipaddress
import json
import secrets
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from runtime.config import parse_address
from runtime.errors import ConfigError

PAGE = Path(__file__).with_name("dashboard.html")
MAX_CLIENTS = 16
CONNECTION_S = 5.0  # a connection lives at most this long
PREVIEW_EVERY_S = 0.2  # at most 5 previews a second
PREVIEW_WIDTH = 320
SERIES_ROWS = 600  # 20 s at 30 fps
DEPTH_RANGE_M = 5.0


def _turbo(values: np.ndarray) -> np.ndarray:
    """A perceptual colour map of values in [0, 1] (a polynomial fit of Google's Turbo)."""
    x = np.clip(values, 0.0, 1.0)[..., None]
    red = [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943]
    green = [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604]
    blue = [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973]
    channels = [sum(c * x**i for i, c in enumerate(coefficients)) for coefficients in (red, green, blue)]
    return (np.clip(np.concatenate(channels, axis=-1), 0, 1) * 255).astype(np.uint8)


class Preview:
    """The loop's mailbox: it sets `frameset`, the dashboard reads it (one reference, no copy)."""

    frameset = None


class Dashboard:
    """Entering starts the server (and says where, and the ARM token); leaving stops it."""

    def __init__(
        self,
        address: str,
        control,
        telemetry,
        preview: Preview,
        about: dict,
        token: str = "",
        arm_from: tuple[str, ...] = ("127.0.0.0/8", "::1/128"),
        say=print,
    ):
        self.host, self.port = parse_address(address)
        self.control, self.telemetry, self.preview, self.about = control, telemetry, preview, about
        self.token = token or secrets.token_urlsafe(9)
        self.token_given = bool(token)
        try:
            self.arm_from = tuple(ipaddress.ip_network(network, strict=False) for network in arm_from)
        except ValueError as error:
            raise ConfigError(f"dashboard.arm_from: {error}") from None
        self.say = say
        self._images: dict[str, tuple[float, bytes]] = {}
        self._images_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(MAX_CLIENTS)

    def __enter__(self) -> Dashboard:
        dashboard = self

        class Handler(_Handler):
            owner = dashboard

        server_class = _Server6 if ":" in self.host else _Server
        try:
            self.server = server_class((self.host, self.port), Handler)
        except OSError as error:
            raise ConfigError(
                f"dashboard: cannot listen on {self.host}:{self.port} ({error.strerror})"
            ) from None
        self.server.slots = self._slots
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, name="dashboard", daemon=True)
        self._thread.start()
        token = "" if self.token_given else f"; ARM token {self.token}"
        self.say(f"edge-run: dashboard on http://{self.host}:{self.port}/ (STOP for anyone{token})")
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=2)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    # what the page asks

    def state(self, since: int) -> dict:
        """The arming state, the VESC's report and the telemetry rows after `since`."""
        telemetry = self.telemetry
        count = telemetry.count
        fresh = min(max(count - since, 0), SERIES_ROWS, len(telemetry.rows) - 1)
        rows = telemetry.recent(fresh).copy() if fresh else telemetry.rows[:0]
        series = {
            "t": np.round(rows["host_s"], 3).tolist(),
            "steering": np.round(rows["steering_rad"].astype(float), 4).tolist(),
            "duty": np.round(rows["duty"].astype(float), 4).tolist(),
            "e2e_ms": np.round(rows["total_ms"].astype(float), 3).tolist(),
            "drops": rows["drops"].tolist(),
        }
        vesc = self.control.vesc
        values = vesc.values
        report = {"description": vesc.description, "last_stop": vesc.last_stop_reason}
        if values is not None:
            report.update(voltage_v=values.voltage_in_v, erpm=values.erpm, current_a=values.current_motor_a,
                          fault=values.fault, temp_fet_c=values.temp_fet_c)  # fmt: skip
        if vesc.firmware is not None:
            report["firmware"] = vesc.firmware.version
        if vesc.app_timeout is not None:
            report["timeout_ms"] = vesc.app_timeout.timeout_ms
        return {
            "count": count,
            "series": series,
            "vesc": report,
            "about": self.about,
            **self.control.status(),
        }

    def image(self, kind: str) -> bytes | None:
        """The newest preview as JPEG, made at most every PREVIEW_EVERY_S (here, not in the loop)."""
        now = time.monotonic()
        with self._images_lock:
            made_s, jpeg = self._images.get(kind, (0.0, b""))
            if now - made_s < PREVIEW_EVERY_S and jpeg:
                return jpeg
            frameset = self.preview.frameset
            if frameset is None or (kind == "depth" and frameset.depth is None):
                return None
            jpeg = _jpeg(_preview(frameset, kind))
            self._images[kind] = (now, jpeg)
            return jpeg

    def may_arm(self, client: str, token: str) -> str:
        """ "" when this client may arm with this token, else why not."""
        try:
            address = ipaddress.ip_address(client.split("%")[0])
        except ValueError:
            return "unknown client address"
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped:
            address = address.ipv4_mapped
        if not any(address in network for network in self.arm_from):
            return f"ARM is not allowed from {address} (dashboard.arm_from)"
        if not hmac.compare_digest(token.encode(), self.token.encode()):
            return "wrong ARM token"
        return ""


def _preview(frameset, kind: str) -> np.ndarray:
    step = max(frameset.rgb.shape[1] // PREVIEW_WIDTH, 1)
    if kind == "rgb":
        return np.ascontiguousarray(frameset.rgb[::step, ::step])
    depth_m = frameset.depth[::step, ::step].astype(np.float32) * 0.001
    colours = _turbo(1.0 - depth_m / DEPTH_RANGE_M)
    colours[depth_m == 0] = 0  # no data: black
    return colours


def _jpeg(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="JPEG", quality=80)
    return buffer.getvalue()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    request_queue_size = MAX_CLIENTS

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):  # full: refuse, do not queue
            self.shutdown_request(request)
            return
        request.settimeout(CONNECTION_S)
        threading.Timer(CONNECTION_S, _close_quietly, (request,)).start()  # however slow it is
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()


class _Server6(_Server):
    address_family = socket.AF_INET6


def _close_quietly(request) -> None:
    try:
        request.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


class _NoSignalWriter(io.BufferedIOBase):
    """Writes with MSG_NOSIGNAL: a browser that hangs up mid-answer is an error for this
    connection, never a SIGPIPE (edge-run stops the car on SIGPIPE)."""

    def __init__(self, connection: socket.socket):
        self.connection = connection

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        self.connection.sendall(data, socket.MSG_NOSIGNAL)
        return len(data)


class _Handler(BaseHTTPRequestHandler):
    owner: Dashboard
    server_version = "edge-run"

    def setup(self) -> None:
        super().setup()
        self.wfile = _NoSignalWriter(self.connection)

    def handle(self) -> None:
        try:
            super().handle()
        except OSError:
            pass  # the client went away (or was cut off): nothing to answer

    def log_message(self, *args) -> None:
        pass  # the journal is for the car, not for every poll

    def _send(self, status: HTTPStatus, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, data: dict, status: HTTPStatus = HTTPStatus.OK) -> None:
        self._send(status, json.dumps(data).encode(), "application/json")

    def do_GET(self) -> None:  # noqa: N802 - the standard library's name
        path, _, query = self.path.partition("?")
        if path == "/":
            self._send(HTTPStatus.OK, PAGE.read_bytes(), "text/html; charset=utf-8")
        elif path == "/state":
            since = int(query.partition("since=")[2] or 0) if query.partition("since=")[2].isdigit() else 0
            self._json(self.owner.state(since))
        elif path in ("/rgb.jpg", "/depth.jpg"):
            jpeg = self.owner.image(path[1:].split(".")[0])
            if jpeg is None:
                self._send(HTTPStatus.NO_CONTENT, b"", "image/jpeg")
            else:
                self._send(HTTPStatus.OK, jpeg, "image/jpeg")
        else:
            self._json({"ok": False, "message": "not found"}, HTTPStatus.NOT_FOUND)

    def do_POST(self) -> None:  # noqa: N802
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(min(length, 1024)) if length > 0 else b""
        if self.path == "/stop":  # never refused
            self._json(self.owner.control.stop("the dashboard"))
        elif self.path == "/arm":
            try:
                token = str(json.loads(body or b"{}").get("token", ""))
            except (json.JSONDecodeError, AttributeError):
                token = ""
            refused = self.owner.may_arm(self.client_address[0], token)
            if refused:
                self._json({"ok": False, "message": f"not armed: {refused}"}, HTTPStatus.FORBIDDEN)
            else:
                self._json(self.owner.control.arm("the dashboard"))
        else:
            self._json({"ok": False, "message": "not found"}, HTTPStatus.NOT_FOUND)
