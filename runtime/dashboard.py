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
only, without a lock; previews are made here, a few a second, only while someone watches. A
server of its own (`_Server`: one selector thread, a few workers) answers short requests (the
page polls); each connection gets a few seconds, an address holds at most `MAX_PER_ADDRESS` and
all at most `MAX_CONNECTIONS` (a newcomer then takes the place of the oldest connection of the
address holding the most: never for a flood from another address), TLS handshakes take turns
(`HANDSHAKES_PER_ROUND`, oldest first), and what it has to say of bad clients is rate-limited:
a slow, garbage or flooding client cannot take it, nor the car, nor the car's journal down.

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
import selectors
import socket
import ssl
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from pathlib import Path

import numpy as np

from runtime.config import parse_address
from runtime.errors import ConfigError
from runtime.telemetry import frame_to_command

PAGE = Path(__file__).with_name("dashboard.html")
MAX_CONNECTIONS = 128  # open at once (a new one then takes the place of a flooder's oldest)
MAX_PER_ADDRESS = 8  # open at once from one address; more are closed as they come
HANDSHAKES_PER_ROUND = 4  # TLS handshake steps per turn of the selector, the oldest connections' first
WORKERS = 4  # threads answering requests other than STOP and lease renewals
QUEUED = 16  # requests waiting for a worker; more are answered 503 at once
CONNECTION_S = 5.0  # a connection lives at most this long
MAX_REQUEST_BYTES = 8192
MAX_BODY_BYTES = 1024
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
            self.server = _Server(self.host, self.port, self, self.tls)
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

    def arm(self, request: _Request) -> tuple[HTTPStatus, dict]:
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

    def renew(self, request: _Request) -> tuple[HTTPStatus, dict]:
        """The page's heartbeat for the ARM it holds: `{"lease": …}` (cheap: the selector
        thread answers it, as STOP)."""
        try:
            lease = json.loads(request.body or b"{}").get("lease", "")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            lease = ""
        if isinstance(lease, str) and self.control.arming.renew(lease):
            return HTTPStatus.OK, {"ok": True, "message": "armed"}
        return HTTPStatus.OK, {"ok": False, "message": "disarmed", **self.control.status()}

    def answer(self, request: _Request) -> tuple[HTTPStatus, bytes, str]:
        """(status, body, content type) for any request but STOP and renewals (which `_Server`
        answers). Only to a Host that is this dashboard's address: a page of another site whose
        name was rebound to the car's address (DNS rebinding) reads nothing."""
        refused = _host_refused(request.headers, self.port)
        if refused:
            return HTTPStatus.FORBIDDEN, _json_bytes({"ok": False, "message": refused}), "application/json"
        if request.method == "GET" and request.path == "/":
            return HTTPStatus.OK, PAGE.read_bytes(), "text/html; charset=utf-8"
        if request.method == "GET" and request.path == "/state":
            since = request.query.partition("since=")[2].partition("&")[0]
            return HTTPStatus.OK, self.state_json(int(since) if _digits(since) else 0), "application/json"
        if request.method == "GET" and request.path in ("/rgb.jpg", "/depth.jpg"):
            jpeg = self.image(request.path[1:].split(".")[0])
            return (HTTPStatus.OK if jpeg else HTTPStatus.NO_CONTENT), jpeg or b"", "image/jpeg"
        if request.method == "POST" and request.path == "/arm":
            status, reply = self.arm(request)
            return status, _json_bytes(reply), "application/json"
        if request.method == "POST" and request.path == "/drop":  # a bad take, from the page only
            refused = _cross_origin(request.headers, self.port, self.scheme)
            if refused or request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
                reply = {"ok": False, "message": f"not dropped: {refused or 'send JSON'}"}
                return HTTPStatus.FORBIDDEN, _json_bytes(reply), "application/json"
            return HTTPStatus.OK, _json_bytes(self.control.drop_last("the dashboard")), "application/json"
        return HTTPStatus.NOT_FOUND, _json_bytes({"ok": False, "message": "not found"}), "application/json"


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


def _digits(text: str, most: int = 18) -> bool:
    """ASCII digits only (str.isdigit also takes '²' and other digits int() refuses)."""
    return 0 < len(text) <= most and text.isascii() and text.isdigit()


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


def tls_context(cert: str, key: str) -> ssl.SSLContext:
    """The server's TLS context from PEM files, or a ConfigError saying which file is wrong."""
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    for name, path in (("tls_cert", cert), ("tls_key", key)):
        if not Path(path).is_file():
            raise ConfigError(f"dashboard.{name}: no file {path}; make a certificate as docs/car.md shows")
    try:
        context.load_cert_chain(cert, key)
    except (ssl.SSLError, ValueError) as error:
        raise ConfigError(
            f"dashboard.tls_cert / tls_key: cannot use {cert} with {key} ({error.reason or error}): "
            "give a PEM certificate and its own private key, unencrypted (docs/car.md)"
        ) from None
    return context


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


class _Connection:
    """One client's socket and what it has sent. Under HTTPS its TLS session runs through memory
    buffers (`ssl.MemoryBIO`) rather than an `SSLSocket`: OpenSSL's own socket writes could raise
    SIGPIPE when a browser hangs up (edge-run stops the car on it), ours go out with MSG_NOSIGNAL,
    and the selector keeps watching the plain socket."""

    __slots__ = ("sock", "address", "opened_s", "buffer", "tls", "_incoming", "_outgoing", "_handshaken")

    def __init__(self, sock: socket.socket, address, opened_s: float, tls: ssl.SSLContext | None = None):
        self.sock, self.address, self.opened_s, self.buffer = sock, address, opened_s, b""
        self.tls = None
        if tls is not None:
            self._incoming, self._outgoing = ssl.MemoryBIO(), ssl.MemoryBIO()
            self.tls = tls.wrap_bio(self._incoming, self._outgoing, server_side=True)
            self._handshaken = False

    def receive(self, data: bytes) -> bytes:
        """What the client said in `data`: itself, or under TLS its plaintext (b"" while the
        handshake goes on). Raises ssl.SSLError for a client that does not speak TLS."""
        if self.tls is None:
            return data
        self._incoming.write(data)
        plain = b""
        try:
            if not self._handshaken:
                self.tls.do_handshake()
                self._handshaken = True
            while chunk := self.tls.read(MAX_REQUEST_BYTES):
                plain += chunk
        except (ssl.SSLWantReadError, ssl.SSLZeroReturnError):
            pass
        finally:
            self._send_raw(self._outgoing.read())
        return plain

    @property
    def handshaking(self) -> bool:
        """A TLS session whose handshake is not done (each step costs the selector thread)."""
        return self.tls is not None and not self._handshaken

    def send(self, data: bytes) -> None:
        if self.tls is not None:
            self.tls.write(data)
            data = self._outgoing.read()
        self._send_raw(data)

    def _send_raw(self, data: bytes) -> None:
        if data:  # MSG_NOSIGNAL: a client that hangs up is never a SIGPIPE (edge-run stops the car on it)
            self.sock.sendall(data, socket.MSG_NOSIGNAL)

    def close(self) -> None:
        if self.tls is not None and self._handshaken:
            try:  # close_notify, as TLS asks; a client gone already does not need it
                self.tls.unwrap()
            except ssl.SSLError:
                pass
            try:
                self._send_raw(self._outgoing.read())
            except OSError:
                pass
        _close(self.sock)


class _Request:
    __slots__ = ("method", "path", "query", "headers", "body", "client")

    def __init__(self, method: str, target: str, headers: dict, body: bytes, client: str):
        self.method, self.headers, self.body, self.client = method, headers, body, client
        self.path, _, self.query = target.partition("?")


class _Server:
    """One thread owns every connection (a selector: accepting, reading, deadlines); a small
    pool of workers answers what takes time (the page, state, previews, ARM).

    STOP is answered first, by the selector thread itself, as soon as a request line starts
    with `POST /stop`: before its headers and body arrive, whatever they hold, and whatever the
    workers are doing; lease renewals (`POST /renew`) are answered there too. No client can
    hold a slot for long or take another's: a connection gets CONNECTION_S to send its request,
    at most MAX_REQUEST_BYTES; an address holds at most MAX_PER_ADDRESS connections (a newcomer
    from it takes the place of its own oldest); when MAX_CONNECTIONS are open, a newcomer takes
    the place of the oldest connection of the address that holds the most, and is turned away
    when every address holds one. So a connection that has said nothing yet, which may be
    someone's STOP, is never closed for a flood from another address. Plain reads go before TLS
    handshakes in each round, and handshakes take turns, oldest first, HANDSHAKES_PER_ROUND a
    round: a flood of handshakes delays a STOP that came before it by a few, not by all.
    """

    def __init__(self, host: str, port: int, owner: Dashboard, tls: ssl.SSLContext | None = None):
        self.tls = tls
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
        except OSError:
            self.listener.close()
            raise
        self.listener.listen(MAX_CONNECTIONS)
        self.listener.setblocking(False)
        self.server_address = self.listener.getsockname()
        self.owner = owner
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ)
        self._wake_read, self._wake_write = socket.socketpair()
        self.selector.register(self._wake_read, selectors.EVENT_READ)
        self.connections: dict[socket.socket, _Connection] = {}
        self.pool = ThreadPoolExecutor(WORKERS, thread_name_prefix="dashboard-worker")
        self._queued = threading.BoundedSemaphore(WORKERS + QUEUED)
        self._running = True

    def serve(self) -> None:
        try:
            while self._running:
                handshakes = 0
                for key, _ in sorted(self.selector.select(timeout=0.25), key=self._turn):
                    try:
                        if key.fileobj is self.listener:
                            self._accept()
                            continue
                        connection = self.connections.get(key.fileobj)  # None: closed earlier in this round
                        if connection is None:
                            continue
                        if connection.handshaking:
                            if handshakes >= HANDSHAKES_PER_ROUND:
                                continue  # still readable: its turn comes in a later round
                            handshakes += 1
                        self._read(connection)
                    except Exception as error:  # noqa: BLE001 - STOP must outlive any one bug
                        self.owner.complain(f"edge-run: dashboard: {error!r}")
                self._expire(time.monotonic())
        finally:
            for connection in list(self.connections.values()):
                self._drop(connection)
            self.selector.close()
            self.listener.close()
            self._wake_read.close()
            self._wake_write.close()

    def shutdown(self) -> None:
        self._running = False
        try:
            self._wake_write.send(b"x")
        except OSError:
            pass  # the server saw _running first and is gone already
        self.pool.shutdown(wait=False, cancel_futures=True)

    def _turn(self, ready) -> tuple:
        """The order of a round: new connections, then plain reads, then handshakes, each oldest
        first."""
        connection = self.connections.get(ready[0].fileobj)
        if connection is None:
            return (0, 0.0)
        return (2 if connection.handshaking else 1, connection.opened_s)

    def _accept(self) -> None:
        while True:
            try:
                sock, address = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of descriptors, say: the connections below make room
                return
            held = collections.Counter(c.address[0] for c in self.connections.values())
            if held[address[0]] >= MAX_PER_ADDRESS:
                self._drop_oldest_of(address[0])  # its share is full: its own oldest gives way
            elif len(self.connections) >= MAX_CONNECTIONS:
                flooder, most = held.most_common(1)[0]
                if most < 2:
                    _close(sock)  # one each: nobody's connection is given up for a newcomer
                    continue
                self._drop_oldest_of(flooder)
            sock.setblocking(False)
            connection = _Connection(sock, address, time.monotonic(), self.tls)
            self.connections[sock] = connection
            self.selector.register(sock, selectors.EVENT_READ)

    def _drop_oldest_of(self, host: str) -> None:
        self._drop(
            min((c for c in self.connections.values() if c.address[0] == host), key=lambda c: c.opened_s)
        )

    def _read(self, connection: _Connection) -> None:
        try:
            data = connection.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        try:
            plain = connection.receive(data) if data else None
        except (ssl.SSLError, OSError):  # not TLS, or gone mid-handshake
            plain = None
        if plain is None:
            self._drop(connection)
            return
        if not plain:
            return  # TLS handshake still going on
        received_s = time.monotonic()
        connection.buffer += plain
        buffer = connection.buffer
        if buffer.startswith(b"POST /stop") and buffer[10:11] in (b" ", b"?"):  # before anything else
            self._release(connection)
            reply = self.owner.control.stop("the dashboard")
            self.owner.stop_ms = (time.monotonic() - received_s) * 1e3
            _reply(connection, HTTPStatus.OK, _json_bytes(reply))
            connection.close()
            return
        request = _parse(buffer, str(connection.address[0]))
        if request is None and len(buffer) < MAX_REQUEST_BYTES:
            return  # not all here yet
        self._release(connection)
        if not isinstance(request, _Request):
            _refuse(connection, HTTPStatus.BAD_REQUEST, request or "request too large")
        elif request.method == "POST" and request.path == "/renew":  # the page's heartbeat: now
            status, reply = self.owner.renew(request)
            _reply(connection, status, _json_bytes(reply))
            connection.close()
        elif not self._queued.acquire(blocking=False):
            _refuse(connection, HTTPStatus.SERVICE_UNAVAILABLE, "busy; try again")
        else:
            self.pool.submit(self._answer, connection, request)

    def _answer(self, connection: _Connection, request: _Request) -> None:
        try:
            connection.sock.setblocking(True)
            connection.sock.settimeout(CONNECTION_S)
            status, body, content_type = self.owner.answer(request)
            _reply(connection, status, body, content_type)
        except Exception as error:  # noqa: BLE001 - one request's bug must not end the dashboard
            self.owner.complain(f"edge-run: dashboard: {request.method} {request.path} failed: {error!r}")
        finally:
            connection.close()
            self._queued.release()

    def _expire(self, now: float) -> None:
        for connection in [c for c in self.connections.values() if now - c.opened_s > CONNECTION_S]:
            self._drop(connection)

    def _release(self, connection: _Connection) -> None:
        """Hands the socket over: the selector no longer watches it."""
        self.selector.unregister(connection.sock)
        del self.connections[connection.sock]

    def _drop(self, connection: _Connection) -> None:
        self._release(connection)
        connection.close()


def _parse(buffer: bytes, client: str):
    """A whole request (`_Request`), None while it is incomplete, or why it is refused (str)."""
    head, separator, rest = buffer.partition(b"\r\n\r\n")
    if not separator:
        return None
    try:
        lines = head.decode("latin-1").split("\r\n")
        method, target, version = lines[0].split(" ")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
    except ValueError:
        return "malformed request"
    if not version.startswith("HTTP/1.") or not target.startswith("/"):
        return "malformed request"
    length = headers.get("content-length", "0")
    if not (_digits(length) or length == "0") or int(length) > MAX_BODY_BYTES:
        return "Content-Length must be a number of at most 1024 bytes"
    if len(rest) < int(length):
        return None
    return _Request(method, target, headers, rest[: int(length)], client)


def _json_bytes(data: dict) -> bytes:
    return json.dumps(data).encode()


def _refuse(connection: _Connection, status: HTTPStatus, message: str) -> None:
    _reply(connection, status, _json_bytes({"ok": False, "message": message}))
    connection.close()


def _reply(connection: _Connection, status: HTTPStatus, body: bytes, content_type="application/json") -> None:
    head = (
        f"HTTP/1.1 {status.value} {status.phrase}\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {len(body)}\r\nCache-Control: no-store\r\nConnection: close\r\n"
        "X-Content-Type-Options: nosniff\r\n\r\n"
    )
    try:
        connection.send(head.encode() + body)
    except (OSError, ssl.SSLError):
        pass  # the client went away: nothing to answer


def _close(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()
