"""`edge-run --dashboard [HOST:]PORT`: a web page served by edge-run itself, to watch the car and
stop it from a laptop or phone next to the track.

The page (`dashboard.html`, no build step) shows the camera's RGB and a colour-mapped depth
view, steering / duty / end-to-end latency / drops as scrolling plots, whether the car is armed
and why (not), the VESC's voltage, faults and ERPM, the model, the last stop. STOP always works
and needs nothing; ARM needs the token printed at start (or `dashboard.token`) and a client in
`dashboard.arm_from`; both go through `runtime.control.Control`, the one arming rule. With
`dashboard.tls_cert` and `tls_key` the page is served over HTTPS (the same server: TLS runs in
memory buffers, so the socket stays the selector's and STOP is still acted on first).

It stays out of the loop's way: the loop hands over the newest frameset by reference (frames are
immutable; no copy on the loop's thread) and the telemetry ring is read here, committed rows
only, without a lock; previews are made here, a few a second, only while someone watches. It is
served by a server of its own (`runtime.dashboard_server`: one selector thread, a few workers,
STOP acted on first, connections capped per address and in all, TLS handshakes in turns), and
what it has to say of bad clients is rate-limited: a slow, garbage or flooding client cannot
take it, nor the car, nor the car's journal down.

ARM holds for a lease (`runtime.arming`): the page renews it (`POST /renew`, answered on the
selector thread like STOP) while its ARM is on and the page is visible; a phone that loses
Wi-Fi or sleeps disarms the car within `safety.arm_lease_ms`.
"""

from __future__ import annotations

import collections
import hmac
import io
import ipaddress
import itertools
import json
import math
import os
import secrets
import sys
import threading
import time
from http import HTTPStatus
from pathlib import Path

import numpy as np

from runtime.config import parse_address
from runtime.dashboard_server import Request, Server, digits, json_bytes, tls_context
from runtime.errors import ConfigError
from runtime.telemetry import frame_to_command

PAGE = Path(__file__).with_name("dashboard.html")
STATE_EVERY_S = 0.1  # /state is made at most this often, whoever asks
# ARM guesses: after ARM_GUESSES wrong tokens within ARM_LOCKOUT_S, ARM is refused for ARM_LOCKOUT_S.
ARM_GUESSES = 5
ARM_LOCKOUT_S = 60.0
PREVIEW_EVERY_S = 0.2  # at most 5 previews a second
SAY_EVERY_S = 10.0  # the dashboard's own complaints: at most a line this often (the journal is the car's)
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


class SeriesCache:
    """The plots' numbers of the telemetry's last SERIES_ROWS committed rows, each row encoded
    once as it comes (not once per request): a page may ask with any `since`, as often as the
    server lets it, for the cost of a join."""

    COLUMNS = (("t", "host_s", 3), ("steering", "steering_rad", 4), ("duty", "duty", 4),
               ("e2e_ms", "total_ms", 3), ("frame_ms", "frame_age_ms", 1), ("drops", "drops", 0))  # fmt: skip

    def __init__(self, telemetry):
        self.telemetry = telemetry
        self.rows: collections.deque[tuple[str, ...]] = collections.deque(maxlen=SERIES_ROWS)
        self.count = 0  # the telemetry's rows encoded so far

    def after(self, since: int) -> tuple[int, bytes]:
        """(rows committed, the JSON object of the columns of the rows after `since`)."""
        telemetry = self.telemetry
        count = telemetry.count
        new = min(count - self.count, SERIES_ROWS, len(telemetry.rows) - 1)
        if new > 0:
            rows = telemetry.recent(new)
            columns = [[_number(value, digits) for value in rows[field].tolist()]
                       for _, field, digits in self.COLUMNS]  # fmt: skip
            self.rows.extend(zip(*columns, strict=True))
        self.count = count
        fresh = min(max(count - since, 0), len(self.rows))
        chosen = list(itertools.islice(self.rows, len(self.rows) - fresh, None))
        columns = list(zip(*chosen, strict=True)) if chosen else [()] * len(self.COLUMNS)
        names = [name for name, _, _ in self.COLUMNS]
        body = ", ".join(
            f'"{name}": [{",".join(column)}]' for name, column in zip(names, columns, strict=True)
        )
        return count, ("{" + body + "}").encode()


def _number(value: float, digits: int) -> str:
    """A JSON number (null where not finite), rounded to `digits`."""
    if not math.isfinite(value):
        return "null"
    return str(int(value)) if digits == 0 else f"{value:.{digits}f}"


class RateLimited:
    """`say`, at most once every `every_s`; the lines held back are counted in the next one. What
    bad clients make the dashboard say must not crowd edge-run's own lines out of the journal
    (journald drops a unit's lines past its rate limit)."""

    def __init__(self, say, every_s: float, clock=time.monotonic):
        self.say, self.every_s, self.clock = say, every_s, clock
        self.held_back = 0
        self._next_s = -math.inf
        self._lock = threading.Lock()

    def __call__(self, text: str) -> None:
        with self._lock:
            now = self.clock()
            if now < self._next_s:
                self.held_back += 1
                return
            more = f" (and {self.held_back} more such since)" if self.held_back else ""
            self.held_back, self._next_s = 0, now + self.every_s
        self.say(text + more)


class Dashboard:
    """Entering starts the server (and says where); leaving stops it.

    ARM needs the token, from a client in `arm_from`, in a same-origin JSON request (a page
    elsewhere cannot send one: no CORS, and the Host must be an address, so a DNS-rebinding
    name is refused), and at most ARM_GUESSES wrong tokens a minute. A token edge-run makes is
    one-time: each ARM replaces it. It is never written to the journal: it is shown on a
    terminal, and written to `token_file` (mode 0600) for a person to read.
    """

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
        token_file: Path | None = None,
        tls: tuple[str, str] | None = None,
    ):
        self.host, self.port = parse_address(address)
        self.tls = tls_context(*tls) if tls else None
        self.control, self.telemetry, self.preview, self.about = control, telemetry, preview, about
        self.token = token or secrets.token_urlsafe(9)
        self.token_given = bool(token)
        self.token_file = token_file
        try:
            self.arm_from = tuple(ipaddress.ip_network(network, strict=False) for network in arm_from)
        except ValueError as error:
            raise ConfigError(f"dashboard.arm_from: {error}") from None
        self.say = say
        self.complain = RateLimited(say, SAY_EVERY_S)  # for bad clients and the dashboard's own bugs
        self._images: dict[str, tuple[float, bytes]] = {}
        self._images_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._series = SeriesCache(telemetry)
        self._arm_lock = threading.Lock()
        self._wrong_guesses: list[float] = []
        self.stop_ms: float | None = None  # the last STOP: request read → stop written to the VESC

    def __enter__(self) -> Dashboard:
        try:
            self.server = Server(self.host, self.port, self, self.tls)
        except OSError as error:
            raise ConfigError(
                f"dashboard: cannot listen on {self.host}:{self.port} ({error.strerror})"
            ) from None
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve, name="dashboard", daemon=True)
        self._thread.start()
        self.say(f"edge-run: dashboard on {self.url} (STOP for anyone)")
        if not self.token_given:
            self._show_token()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self._thread.join(timeout=2)
        if self.token_file is not None and not self.token_given:
            self.token_file.unlink(missing_ok=True)

    def _show_token(self) -> None:
        """The made token, to a person and not to the journal: on the terminal, and in
        `token_file` (0600), whose path alone is said."""
        if sys.stdout.isatty():
            print(f"edge-run: dashboard ARM token {self.token} (one-time)", flush=True)
        if self.token_file is not None:
            _write_private(self.token_file, self.token + "\n")
            if not sys.stdout.isatty():
                self.say(f"edge-run: the dashboard's ARM token is in {self.token_file} (one-time)")

    @property
    def url(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}/"

    @property
    def scheme(self) -> str:
        return "https" if self.tls else "http"

    # what the page asks

    def state_json(self, since: int) -> bytes:
        """`state(since)` as JSON: the rows' numbers are encoded once, as they come, so a request
        costs a join of the rows it asks for, whatever `since` it sends."""
        with self._state_lock:
            count, series = self._series.after(since)
        rest = json.dumps(self.state(count))
        return b'{"series": ' + series + b", " + rest[1:].encode()

    def state(self, count: int) -> dict:
        """The arming state, the VESC's report and the last second's frame→command p50 and p99
        (the rows are `state_json`'s)."""
        recent = self.telemetry.recent(min(count, 256))  # more than a second at 90 fps
        last_second = recent[recent["host_s"] >= recent["host_s"][-1] - 1.0] if len(recent) else recent
        latency = frame_to_command(last_second) if len(last_second) else None
        return {"count": count, "vesc": vesc_report(self.control.vesc), "about": self.about,
                "stop_ms": self.stop_ms, "frame_to_command_ms": latency, **self.control.status()}  # fmt: skip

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

    def arm(self, request: Request) -> tuple[HTTPStatus, dict]:
        """ARM from the page, if `may_arm` allows it; a made token is then replaced."""
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            return HTTPStatus.UNSUPPORTED_MEDIA_TYPE, {"ok": False, "message": "not armed: send JSON"}
        refused = _cross_origin(request.headers, self.port, self.scheme)
        if refused:
            return HTTPStatus.FORBIDDEN, {"ok": False, "message": f"not armed: {refused}"}
        try:
            token = json.loads(request.body or b"{}").get("token", "")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            token = ""
        with self._arm_lock:
            refused = self.may_arm(request.client, token if isinstance(token, str) else "")
            if refused:
                return HTTPStatus.FORBIDDEN, {"ok": False, "message": f"not armed: {refused}"}
            if not self.token_given:
                self.token = secrets.token_urlsafe(9)
                self._show_token()
        return HTTPStatus.OK, self.control.arm("the dashboard")

    def may_arm(self, client: str, token: str) -> str:
        """ "" when this client may arm with this token, else why not (and a wrong token
        counts against the guesses allowed)."""
        now = time.monotonic()
        self._wrong_guesses = [at for at in self._wrong_guesses if now - at < ARM_LOCKOUT_S]
        if len(self._wrong_guesses) >= ARM_GUESSES:
            wait_s = ARM_LOCKOUT_S - (now - self._wrong_guesses[0])
            return f"too many wrong ARM tokens; try again in {wait_s:.0f} s"
        try:
            address = ipaddress.ip_address(client.split("%")[0])
        except ValueError:
            return "unknown client address"
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped:
            address = address.ipv4_mapped
        if not any(address in network for network in self.arm_from):
            return f"ARM is not allowed from {address} (dashboard.arm_from)"
        if self.tls is None and not address.is_loopback:
            return f"ARM over plain HTTP only from this computer, not {address}: serve the page over HTTPS"
        if not hmac.compare_digest(token.encode(), self.token.encode()):
            self._wrong_guesses.append(now)
            return "wrong ARM token"
        return ""

    def renew(self, request: Request) -> tuple[HTTPStatus, dict]:
        """The page's heartbeat for the ARM it holds: `{"lease": …}` (cheap: the selector
        thread answers it, as STOP)."""
        try:
            lease = json.loads(request.body or b"{}").get("lease", "")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            lease = ""
        if isinstance(lease, str) and self.control.arming.renew(lease):
            return HTTPStatus.OK, {"ok": True, "message": "armed"}
        return HTTPStatus.OK, {"ok": False, "message": "disarmed", **self.control.status()}

    def answer(self, request: Request) -> tuple[HTTPStatus, bytes, str]:
        """(status, body, content type) for any request but STOP and renewals (which the server
        answers itself). Only to a Host that is this dashboard's address: a page of another site whose
        name was rebound to the car's address (DNS rebinding) reads nothing."""
        refused = _host_refused(request.headers, self.port)
        if refused:
            return HTTPStatus.FORBIDDEN, json_bytes({"ok": False, "message": refused}), "application/json"
        if request.method == "GET" and request.path == "/":
            return HTTPStatus.OK, PAGE.read_bytes(), "text/html; charset=utf-8"
        if request.method == "GET" and request.path == "/state":
            since = request.query.partition("since=")[2].partition("&")[0]
            return HTTPStatus.OK, self.state_json(int(since) if digits(since) else 0), "application/json"
        if request.method == "GET" and request.path in ("/rgb.jpg", "/depth.jpg"):
            jpeg = self.image(request.path[1:].split(".")[0])
            return (HTTPStatus.OK if jpeg else HTTPStatus.NO_CONTENT), jpeg or b"", "image/jpeg"
        if request.method == "POST" and request.path == "/arm":
            status, reply = self.arm(request)
            return status, json_bytes(reply), "application/json"
        if request.method == "POST" and request.path == "/drop":  # a bad take, from the page only
            refused = _cross_origin(request.headers, self.port, self.scheme)
            if refused or request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
                reply = {"ok": False, "message": f"not dropped: {refused or 'send JSON'}"}
                return HTTPStatus.FORBIDDEN, json_bytes(reply), "application/json"
            return HTTPStatus.OK, json_bytes(self.control.drop_last("the dashboard")), "application/json"
        return HTTPStatus.NOT_FOUND, json_bytes({"ok": False, "message": "not found"}), "application/json"


def vesc_report(vesc) -> dict:
    """What the page shows of the VESC: its port, last stop, values and how old they are."""
    reports = vesc.reports
    values = reports.values
    report = {"description": vesc.description, "last_stop": vesc.last_stop_reason}
    if values is not None:
        report.update(voltage_v=values.voltage_in_v, erpm=values.erpm, current_a=values.current_motor_a,
                      fault=values.fault, temp_fet_c=values.temp_fet_c)  # fmt: skip
    if (age_ms := reports.values_age_ms) is not None:
        report["values_age_ms"] = round(age_ms)
    if reports.firmware is not None:
        report["firmware"] = reports.firmware.version
    if reports.app_timeout is not None:
        report["timeout_ms"] = reports.app_timeout.timeout_ms
    return report


def _write_private(path: Path, text: str) -> None:
    """`text` into `path`, mode 0600 from its first byte, replaced whole (never half written):
    written to a new file of a random name that must not exist (O_EXCL) and is not followed if
    it is a link (O_NOFOLLOW), so a link planted in the directory writes the token nowhere."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{secrets.token_hex(8)}")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
    with os.fdopen(os.open(temporary, flags, 0o600), "w") as file:
        file.write(text)
    os.replace(temporary, path)


def _host_refused(headers: dict, port: int) -> str:
    """Why a request's Host is not this dashboard's ("" if it is): an address (or localhost)
    and this port. A name could be one rebound to the car's address by someone else's page."""
    host = headers.get("host", "")
    name, _, given_port = host.rpartition(":") if not host.endswith("]") else (host, "", "")
    name = name.strip("[]")
    try:
        literal = name == "localhost" or ipaddress.ip_address(name) is not None
    except ValueError:
        literal = False
    if not literal or given_port != str(port):
        return f"Host {host!r:.80} is not this dashboard's address (open it by its address and port)"
    return ""


def _cross_origin(headers: dict, port: int, scheme: str) -> str:
    """Why a request did not come from this dashboard's own page ("" if it did): its Host must
    be this dashboard's (`_host_refused`), and its Origin, when a browser sends one, that host."""
    refused = _host_refused(headers, port)
    if refused:
        return refused
    host = headers.get("host", "")
    origin = headers.get("origin")
    if origin is not None and origin != f"{scheme}://{host}":
        return f"a page from {origin!r:.80} may not arm the car"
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
