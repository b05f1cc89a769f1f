"""The control channel: `edge-run arm`, `edge-run stop` and `edge-run status` talk to the
running edge-run over a Unix socket that only its user and group may open (mode 0660).

One request a connection, one line each way: `arm`, `stop` or `status` in; a JSON object out
(`ok`, `message`, and the state). STOP is never refused and acts at once, on the channel's own
thread (the car is stopped before the reply goes out; no thread is started for it, so a process
at its task limit still stops). ARM is decided by the loop at its next step, by the one arming
rule (`runtime.arming`), only for root or edge-run's own user (SO_PEERCRED), and holds for as
long as its connection does: the client sends `renew` lines (`ArmHold`; `edge-run arm` runs
until Ctrl-C), and a connection that closes or falls silent for `safety.arm_lease_ms` disarms.
The dashboard uses the same `Control`.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import struct
import threading
import time
from pathlib import Path

from runtime.errors import ConfigError

REQUESTS = ("arm", "stop", "status")
MAX_REQUEST_BYTES = 64
CLIENT_TIMEOUT_S = 3.0
REQUEST_WAIT_S = 0.2  # a connection must say what it wants this soon (the next one waits meanwhile)
ACCEPT_RETRY_S = 0.05  # after accept fails (out of descriptors, say), before trying again
RENEW_EVERY_S = 0.1  # how often an ArmHold renews its lease


def socket_path(configured: str) -> Path:
    """`safety.control_socket`, or where edge-run puts it: systemd's RuntimeDirectory
    (/run/edge-run), else $XDG_RUNTIME_DIR, else /tmp (per user)."""
    if configured:
        return Path(configured)
    if os.environ.get("RUNTIME_DIRECTORY"):
        return Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0]) / "control.sock"
    if Path("/run/edge-run").is_dir():
        return Path("/run/edge-run/control.sock")
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "edge-run.sock"
    return Path(f"/tmp/edge-run-{os.getuid()}.sock")


class Control:
    """What a person may ask of the running car, whatever the channel: `stop(who)` at once,
    `arm(who)` through the arming rule, `status()` for display."""

    def __init__(self, arming, vesc, describe=lambda: {}):
        self.arming, self.vesc, self.describe = arming, vesc, describe
        self.recorder = None  # the run's EpisodeRecorder, when it records
        self.drop_s = 5.0  # what `drop_last` drops (output.drop_last_s)

    def stop(self, who: str) -> dict:
        reason = f"STOP from {who}"
        delivered = self.vesc.stop(reason)
        self.arming.person_stopped(reason)
        message = "stopped" if delivered else "stop sent, but it did not reach the VESC port"
        return {"ok": delivered, "message": message, **self.status()}

    def arm(self, who: str) -> dict:
        """ARM through the arming rule; `lease` in the reply is what the requester renews."""
        accepted, message, lease = self.arming.request(who)
        return {"ok": accepted, "message": message, "lease": lease, **self.status()}

    def drop_last(self, who: str) -> dict:
        """The last `drop_s` seconds of the recording marked as a bad take (moves nothing)."""
        if self.recorder is None:
            return {"ok": False, "message": "not recording (edge-run --record)", **self.status()}
        return {"ok": True, "message": f"{self.recorder.drop_last(self.drop_s)}, by {who}", **self.status()}

    def status(self) -> dict:
        return {"armed": self.arming.armed, "state": self.arming.status, **self.describe()}


class ControlServer:
    """The Unix socket of `Control`; entering creates it (refusing when another edge-run is
    listening there), leaving removes it."""

    def __init__(self, path: Path, control: Control):
        self.path, self.control = Path(path), control
        self._socket: socket.socket | None = None

    def __enter__(self) -> ControlServer:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise ConfigError(f"safety.control_socket: {self.path} exists and is not a socket")
            if _listening(self.path):
                raise ConfigError(
                    f"another edge-run is running (its control socket {self.path} answers); stop it first"
                )
            self.path.unlink()  # left behind by an edge-run that did not end cleanly
        server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        umask = os.umask(0o117)  # created 0660 at once: never open to others, not even briefly
        try:
            server.bind(str(self.path))
        finally:
            os.umask(umask)
        server.listen(8)
        self._socket = server
        threading.Thread(target=self._serve, name="control", daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        server, self._socket = self._socket, None
        if server is not None:
            server.close()
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def _serve(self) -> None:
        """Accepts for the whole run: an accept that fails (EMFILE, ENFILE, EAGAIN) is tried again,
        and no one connection's failure ends the channel."""
        while self._socket is not None:
            try:
                connection, _ = self._socket.accept()
            except OSError:
                if self._socket is None:
                    return  # closed
                time.sleep(ACCEPT_RETRY_S)
                continue
            try:
                self._answer(connection)
            except Exception:  # noqa: BLE001 - the channel outlives any one client (and STOP with it)
                _close(connection)

    def _answer(self, connection: socket.socket) -> None:
        """STOP and STATUS here, at once; ARM on a thread of its own, which holds the lease."""
        connection.settimeout(REQUEST_WAIT_S)
        try:
            request = connection.recv(MAX_REQUEST_BYTES).decode("ascii", "replace").strip().lower()
        except OSError:
            request = ""
        if request == "arm":
            refused = self._may_arm(connection)
            if not refused:
                try:
                    threading.Thread(target=self._hold, args=(connection,), name="control-arm",
                                     daemon=True).start()  # fmt: skip
                    return
                except RuntimeError as error:  # no thread to be had (TasksMax): no ARM either
                    refused = f"not armed: edge-run cannot start a thread ({error})"
            reply = {"ok": False, "message": refused, **self.control.status()}
        elif request == "stop":
            reply = self.control.stop("the control channel")
        elif request == "status":
            reply = {"ok": True, "message": "", **self.control.status()}
        else:
            reply = {"ok": False, "message": f"unknown request {request!r}; ask {', '.join(REQUESTS)}"}
        _send(connection, reply)
        _close(connection)

    @staticmethod
    def _may_arm(connection: socket.socket) -> str:
        """ "" when the peer may arm (root, or the user edge-run runs as), else why not."""
        ucred = connection.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        _, uid, _ = struct.unpack("3i", ucred)
        if uid in (0, os.getuid()):
            return ""
        return f"not armed: ARM is for root and the user edge-run runs as (uid {os.getuid()}), not uid {uid}"

    def _hold(self, connection: socket.socket) -> None:
        """ARM, then the lease for as long as the client renews it on this connection."""
        lease, reason = "", "edge-run arm ended (its connection closed)"
        try:
            answer = self.control.arm("the control channel")
            _send(connection, {key: value for key, value in answer.items() if key != "lease"})
            lease = answer.get("lease", "")
            if not (answer["ok"] and lease):
                return
            # The arming rule lapses a silent lease on its own (and says so); this only ends the wait.
            connection.settimeout(self.control.arming.lease_ms / 1000.0 + 0.5)
            while True:
                try:
                    data = connection.recv(MAX_REQUEST_BYTES)
                except TimeoutError:
                    return
                if not data:
                    return
                if not self.control.arming.renew(lease):
                    reason = ""
                    _send(connection, {"ok": False, "message": "disarmed", **self.control.status()})
                    return
        except OSError:
            return
        finally:
            if lease and reason:
                self.control.arming.release(lease, reason)
            _close(connection)


def _send(connection: socket.socket, reply: dict) -> None:
    try:  # MSG_NOSIGNAL: a client that left is no SIGPIPE (which stops the car)
        connection.sendall((json.dumps(reply) + "\n").encode(), socket.MSG_NOSIGNAL)
    except OSError:
        pass


def _close(connection: socket.socket) -> None:
    try:
        connection.close()
    except OSError:
        pass


def _listening(path: Path) -> bool:
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        probe.close()


def ask(path: Path, request: str) -> dict:
    """The client side: one request to a running edge-run; ConfigError when none answers. (An
    ARM asked this way ends with the connection: `ArmHold` keeps it.)"""
    client = _connect(path)
    try:
        client.sendall(request.encode() + b"\n")
        return _read_reply(client, path)
    except OSError as error:
        raise ConfigError(f"{path}: edge-run does not answer ({error})") from None
    finally:
        client.close()


class ArmHold:
    """ARM held for as long as this lives: entering asks to arm (`reply` says what came of it);
    while `armed`, a thread renews the lease every RENEW_EVERY_S; when edge-run disarms for any
    reason, `reply` says so and `armed` turns False. Leaving (or the process ending, however)
    closes the connection, which disarms the car."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.reply: dict = {}
        self.ended = threading.Event()
        self._client: socket.socket | None = None

    @property
    def armed(self) -> bool:
        return bool(self.reply.get("ok")) and not self.ended.is_set()

    def __enter__(self) -> ArmHold:
        self._client = _connect(self.path)
        try:
            self._client.sendall(b"arm\n")
            self.reply = _read_reply(self._client, self.path)
        except (OSError, ConfigError) as error:
            self.__exit__()
            raise ConfigError(f"{self.path}: edge-run does not answer ({error})") from None
        if self.reply.get("ok"):
            threading.Thread(target=self._renew, name="arm-hold", daemon=True).start()
        else:
            self.ended.set()
        return self

    def _renew(self) -> None:
        client = self._client
        client.settimeout(RENEW_EVERY_S)
        while not self.ended.is_set():
            try:
                client.sendall(b"renew\n", socket.MSG_NOSIGNAL)
                data = client.recv(65536)  # nothing comes unless the car was disarmed
            except TimeoutError:
                continue
            except OSError:
                data = b""
            if data:
                try:
                    self.reply = json.loads(data.split(b"\n")[0])
                except json.JSONDecodeError:
                    self.reply = {"ok": False, "message": "disarmed"}
            else:
                self.reply = {**self.reply, "ok": False, "message": "edge-run closed the connection"}
            self.ended.set()

    def __exit__(self, *exc) -> None:
        self.ended.set()
        client, self._client = self._client, None
        if client is not None:
            _close(client)


def _connect(path: Path) -> socket.socket:
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.settimeout(CLIENT_TIMEOUT_S)
    try:
        client.connect(str(path))
    except FileNotFoundError:
        client.close()
        raise ConfigError(f"no edge-run is running here (no control socket {path})") from None
    except PermissionError:
        client.close()
        raise ConfigError(
            f"{path}: permission denied; join the group edge-run runs as (e.g. dialout)"
        ) from None
    except OSError as error:
        client.close()
        raise ConfigError(f"{path}: edge-run does not answer ({error})") from None
    return client


def _read_reply(client: socket.socket, path: Path) -> dict:
    data = b""
    while not data.endswith(b"\n"):
        chunk = client.recv(65536)
        if not chunk:
            break
        data += chunk
    try:
        return json.loads(data)
    except json.JSONDecodeError:
        raise ConfigError(f"{path}: not an edge-run control socket (answer {data[:60]!r})") from None
