"""The dashboard's own HTTP server (HTTPS with `tls_context`): one selector thread owns every
connection, a few workers answer what takes time, and STOP is acted on first.

The app it serves (`runtime.dashboard.Dashboard`, its `owner`) answers through `answer(request)`
(status, body, content type), `renew(request)` (status, reply) and `control.stop(who)`, and hears
of bad clients through `complain(text)`; the server writes how long the last STOP took to
`owner.stop_ms`.
"""

from __future__ import annotations

import collections
import json
import selectors
import socket
import ssl
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from pathlib import Path

from runtime.errors import ConfigError

MAX_CONNECTIONS = 128  # open at once (a new one then takes the place of a flooder's oldest)
MAX_PER_ADDRESS = 8  # open at once from one address; more are closed as they come
HANDSHAKES_PER_ROUND = 4  # TLS handshake steps per turn of the selector, the oldest connections' first
WORKERS = 4  # threads answering requests other than STOP and lease renewals
QUEUED = 16  # requests waiting for a worker; more are answered 503 at once
CONNECTION_S = 5.0  # a connection lives at most this long
MAX_REQUEST_BYTES = 8192
MAX_BODY_BYTES = 1024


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


def digits(text: str, most: int = 18) -> bool:
    """ASCII digits only (str.isdigit also takes '²' and other digits int() refuses)."""
    return 0 < len(text) <= most and text.isascii() and text.isdigit()


class Connection:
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


class Request:
    __slots__ = ("method", "path", "query", "headers", "body", "client")

    def __init__(self, method: str, target: str, headers: dict, body: bytes, client: str):
        self.method, self.headers, self.body, self.client = method, headers, body, client
        self.path, _, self.query = target.partition("?")


class Server:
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

    def __init__(self, host: str, port: int, owner, tls: ssl.SSLContext | None = None):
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
        self.connections: dict[socket.socket, Connection] = {}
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
            connection = Connection(sock, address, time.monotonic(), self.tls)
            self.connections[sock] = connection
            self.selector.register(sock, selectors.EVENT_READ)

    def _drop_oldest_of(self, host: str) -> None:
        self._drop(
            min((c for c in self.connections.values() if c.address[0] == host), key=lambda c: c.opened_s)
        )

    def _read(self, connection: Connection) -> None:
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
            _reply(connection, HTTPStatus.OK, json_bytes(reply))
            connection.close()
            return
        request = parse_request(buffer, str(connection.address[0]))
        if request is None and len(buffer) < MAX_REQUEST_BYTES:
            return  # not all here yet
        self._release(connection)
        if not isinstance(request, Request):
            _refuse(connection, HTTPStatus.BAD_REQUEST, request or "request too large")
        elif request.method == "POST" and request.path == "/renew":  # the page's heartbeat: now
            status, reply = self.owner.renew(request)
            _reply(connection, status, json_bytes(reply))
            connection.close()
        elif not self._queued.acquire(blocking=False):
            _refuse(connection, HTTPStatus.SERVICE_UNAVAILABLE, "busy; try again")
        else:
            self.pool.submit(self._answer, connection, request)

    def _answer(self, connection: Connection, request: Request) -> None:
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

    def _release(self, connection: Connection) -> None:
        """Hands the socket over: the selector no longer watches it."""
        self.selector.unregister(connection.sock)
        del self.connections[connection.sock]

    def _drop(self, connection: Connection) -> None:
        self._release(connection)
        connection.close()


def parse_request(buffer: bytes, client: str):
    """A whole request (`Request`), None while it is incomplete, or why it is refused (str)."""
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
    if not (digits(length) or length == "0") or int(length) > MAX_BODY_BYTES:
        return "Content-Length must be a number of at most 1024 bytes"
    if len(rest) < int(length):
        return None
    return Request(method, target, headers, rest[: int(length)], client)


def json_bytes(data: dict) -> bytes:
    return json.dumps(data).encode()


def _refuse(connection: Connection, status: HTTPStatus, message: str) -> None:
    _reply(connection, status, json_bytes({"ok": False, "message": message}))
    connection.close()


def _reply(connection: Connection, status: HTTPStatus, body: bytes, content_type="application/json") -> None:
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
