"""The control channel: `edge-run arm`, `edge-run stop` and `edge-run status` talk to the
running edge-run over a Unix socket that only its user and group may open (mode 0660).

One request a connection, one line each way: `arm`, `stop` or `status` in; a JSON object out
(`ok`, `message`, and the state). STOP is never refused and acts at once, from the channel's
own thread (the car is stopped before the reply goes out); ARM is decided by the loop at its
next step, by the one arming rule (`runtime.arming`). The dashboard uses the same `Control`.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
from pathlib import Path

from runtime.errors import ConfigError

REQUESTS = ("arm", "stop", "status")
MAX_REQUEST_BYTES = 64
CLIENT_TIMEOUT_S = 3.0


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

    def stop(self, who: str) -> dict:
        reason = f"STOP from {who}"
        delivered = self.vesc.stop(reason)
        self.arming.person_stopped(reason)
        message = "stopped" if delivered else "stop sent, but it did not reach the VESC port"
        return {"ok": delivered, "message": message, **self.status()}

    def arm(self, who: str) -> dict:
        accepted, message = self.arming.request(who)
        return {"ok": accepted, "message": message, **self.status()}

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
        while self._socket is not None:
            try:
                connection, _ = self._socket.accept()
            except OSError:
                return  # closed
            threading.Thread(target=self._answer, args=(connection,), daemon=True).start()

    def _answer(self, connection: socket.socket) -> None:
        with connection:
            connection.settimeout(CLIENT_TIMEOUT_S)
            try:
                request = connection.recv(MAX_REQUEST_BYTES).decode("ascii", "replace").strip().lower()
            except OSError:
                return
            if request == "stop":
                reply = self.control.stop("the control channel")
            elif request == "arm":
                reply = self.control.arm("the control channel")
            elif request == "status":
                reply = {"ok": True, "message": "", **self.control.status()}
            else:
                reply = {"ok": False, "message": f"unknown request {request!r}; ask {', '.join(REQUESTS)}"}
            try:  # MSG_NOSIGNAL: a client that left is no SIGPIPE (which stops the car)
                connection.sendall((json.dumps(reply) + "\n").encode(), socket.MSG_NOSIGNAL)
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
    """The client side: one request to a running edge-run; ConfigError when none answers."""
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.settimeout(CLIENT_TIMEOUT_S)
    try:
        client.connect(str(path))
        client.sendall(request.encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = client.recv(65536)
            if not chunk:
                break
            data += chunk
    except FileNotFoundError:
        raise ConfigError(f"no edge-run is running here (no control socket {path})") from None
    except PermissionError:
        raise ConfigError(
            f"{path}: permission denied; join the group edge-run runs as (e.g. dialout)"
        ) from None
    except OSError as error:
        raise ConfigError(f"{path}: edge-run does not answer ({error})") from None
    finally:
        client.close()
    try:
        return json.loads(data)
    except json.JSONDecodeError:
        raise ConfigError(f"{path}: not an edge-run control socket (answer {data[:60]!r})") from None
