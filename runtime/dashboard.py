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
page polls); each connection gets a few seconds and there are at most `MAX_CONNECTIONS` at once,
so a slow or garbage client cannot take it, nor the car, down.
"""

from __future__ import annotations

import hmac
import io
import ipaddress
import json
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

PAGE = Path(__file__).with_name("dashboard.html")
MAX_CONNECTIONS = 128  # open at once; the oldest is closed to make room for a new one
WORKERS = 4  # threads answering requests other than STOP
QUEUED = 16  # requests waiting for a worker; more are answered 503 at once
CONNECTION_S = 5.0  # a connection lives at most this long
MAX_REQUEST_BYTES = 8192
MAX_BODY_BYTES = 1024
STATE_EVERY_S = 0.1  # /state is made at most this often, whoever asks
# ARM guesses: after ARM_GUESSES wrong tokens within ARM_LOCKOUT_S, ARM is refused for ARM_LOCKOUT_S.
ARM_GUESSES = 5
ARM_LOCKOUT_S = 60.0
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
        self._images: dict[str, tuple[float, bytes]] = {}
        self._images_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._state: tuple[float, int, bytes] = (-1.0, -1, b"")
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
        """`state(since)` as JSON, made at most every STATE_EVERY_S for the same `since` and
        the same rows (every page polling at once costs one serialization)."""
        now = time.monotonic()
        with self._state_lock:
            made_s, key, body = self._state
            wanted = (since, self.telemetry.count)
            if now - made_s < STATE_EVERY_S and key == wanted:
                return body
            body = json.dumps(self.state(since)).encode()
            self._state = (now, wanted, body)
            return body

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
        values = vesc.reports.values
        report = {"description": vesc.description, "last_stop": vesc.last_stop_reason}
        if values is not None:
            report.update(voltage_v=values.voltage_in_v, erpm=values.erpm, current_a=values.current_motor_a,
                          fault=values.fault, temp_fet_c=values.temp_fet_c)  # fmt: skip
        if vesc.reports.firmware is not None:
            report["firmware"] = vesc.reports.firmware.version
        if vesc.reports.app_timeout is not None:
            report["timeout_ms"] = vesc.reports.app_timeout.timeout_ms
        return {
            "count": count,
            "series": series,
            "vesc": report,
            "about": self.about,
            "stop_ms": self.stop_ms,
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
        if not hmac.compare_digest(token.encode(), self.token.encode()):
            self._wrong_guesses.append(now)
            return "wrong ARM token"
        return ""

    def answer(self, request: _Request) -> tuple[HTTPStatus, bytes, str]:
        """(status, body, content type) for any request but STOP (which `_Server` answers)."""
        if request.method == "GET" and request.path == "/":
            return HTTPStatus.OK, PAGE.read_bytes(), "text/html; charset=utf-8"
        if request.method == "GET" and request.path == "/state":
            since = request.query.partition("since=")[2].partition("&")[0]
            return HTTPStatus.OK, self.state_json(int(since) if since.isdigit() else 0), "application/json"
        if request.method == "GET" and request.path in ("/rgb.jpg", "/depth.jpg"):
            jpeg = self.image(request.path[1:].split(".")[0])
            return (HTTPStatus.OK if jpeg else HTTPStatus.NO_CONTENT), jpeg or b"", "image/jpeg"
        if request.method == "POST" and request.path == "/arm":
            status, reply = self.arm(request)
            return status, _json_bytes(reply), "application/json"
        return HTTPStatus.NOT_FOUND, _json_bytes({"ok": False, "message": "not found"}), "application/json"


def _write_private(path: Path, text: str) -> None:
    """`text` into `path`, mode 0600 from its first byte, replaced whole (never half written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".new")
    descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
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


def _cross_origin(headers: dict, port: int, scheme: str) -> str:
    """Why a request did not come from this dashboard's own page ("" if it did): its Host must
    be an address (or localhost) and this port, and its Origin, when a browser sends one, that
    same host."""
    host = headers.get("host", "")
    name, _, given_port = host.rpartition(":") if not host.endswith("]") else (host, "", "")
    name = name.strip("[]")
    try:
        literal = name == "localhost" or ipaddress.ip_address(name) is not None
    except ValueError:
        literal = False
    if not literal or given_port != str(port):
        return f"Host {host!r:.80} is not this dashboard's address"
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
    workers are doing. No client can hold a slot for long: a connection gets CONNECTION_S to
    send its request, at most MAX_REQUEST_BYTES, and when MAX_CONNECTIONS are open the oldest
    is closed to make room (so a flood of idle connections never keeps a STOP out).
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
                for key, _ in self.selector.select(timeout=0.25):
                    try:
                        if key.fileobj is self.listener:
                            self._accept()
                        elif key.fileobj in self.connections:  # not closed earlier in this round
                            self._read(self.connections[key.fileobj])
                    except Exception as error:  # noqa: BLE001 - STOP must outlive any one bug
                        self.owner.say(f"edge-run: dashboard: {error!r}")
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

    def _accept(self) -> None:
        while True:
            try:
                sock, address = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of descriptors, say: the connections below make room
                return
            if len(self.connections) >= MAX_CONNECTIONS:
                self._drop(min(self.connections.values(), key=lambda c: c.opened_s))
            sock.setblocking(False)
            connection = _Connection(sock, address, time.monotonic(), self.tls)
            self.connections[sock] = connection
            self.selector.register(sock, selectors.EVENT_READ)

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
            self.owner.say(f"edge-run: dashboard: {request.method} {request.path} failed: {error!r}")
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
    if not length.isdigit() or int(length) > MAX_BODY_BYTES:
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
