"""The four ways systemd ends edge-run's whole unit, the guard with it, tried on the shipped unit
(`runtime/deploy/edge-run.service`) under a real systemd, with a virtual VESC on a pseudo-terminal
outside the unit listening (`tests.support.RawVesc`, which decodes the wire itself):

- `systemctl stop` of an edge-run that does not end in time: the final SIGKILL after
  TimeoutStopSec, to every process of the unit;
- `systemctl kill -s KILL edge-run`;
- systemd-oomd: every process of the unit's cgroup SIGKILLed from outside (what oomd does);
- `systemctl freeze edge-run`: every process stopped, nothing killed.

Each is tried while the car drives (armed, duty > 0 on the wire). A kill must end in zero duty and
the neutral servo on the wire (the unit's `ExecStopPost=edge-run stop --vesc`) and no driving
command after it, also not from the edge-run systemd restarts (it starts disarmed); a frozen unit
must go silent on the wire (the VESC's own timeout, which edge-run requires, then stops the car)
and, thawed, not drive again until a person arms it.

It needs root, systemd, `unshare` and overlayfs, and leaves this machine as it was: its systemd
runs in new PID and mount namespaces on an overlay of `/` (whatever it writes goes to a tmpfs;
`/tmp` and `/run` are its own), boots nothing but a target of its own and the unit, and is
killed at the end. The unit runs as shipped plus one drop-in of what the sandbox needs (it is
printed in the report): its ExecStart/ExecStopPost on this checkout's venv with the synthetic
camera and the bundled model, the pty allowed as its device, no default dependencies (nothing
else boots); the udev device it waits for is masked (no udev).

    python -m tools.systemd_kill_paths [--out results/safety/systemd-kill-paths.md]
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import termios
import time
from pathlib import Path

from tests.support import RawVesc

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "runtime/deploy/edge-run.service"
VENV = Path(sys.prefix)
# What the unit runs from this machine: the checkout, its venv, the Python the venv was made from.
HOST_PATHS = sorted({ROOT, VENV, Path(sys.base_prefix).resolve()})
MODEL = ROOT / "edge/sim/models/early-lstm.onnx"
DUTY = 0.08
STOP_TIMEOUT_S = 5  # the unit's TimeoutStopSec


def _unit_line(key: str) -> str:
    """The shipped unit's `key=` line, on this checkout's venv instead of the car's /opt/edge."""
    line = next(line for line in UNIT.read_text().splitlines() if line.startswith(key + "="))
    return line.replace("/opt/edge/.venv", str(VENV))


SANDBOX_DROP_IN = f"""[Unit]
# The sandbox boots nothing else: no sysinit, no journald, no udev.
DefaultDependencies=no

[Service]
# The shipped commands on this checkout's venv; the synthetic camera drives the pty's VESC.
ExecStart=
{_unit_line("ExecStart")} --port {{port}}
ExecStopPost=
{_unit_line("ExecStopPost")}
# The virtual VESC's tty is a pseudo-terminal, not a ttyACM.
DeviceAllow=char-pts rw
# No journald here: what edge-run and its ExecStopPost say goes to a file.
StandardOutput=append:/run/edge-run.log
StandardError=append:/run/edge-run.log
# This machine's Python lives under /root (pyenv); the car's venv uses /usr/bin/python3.
ProtectHome=read-only
""" + (
    "# This checkout lives under /tmp, which PrivateTmp would hide from the unit.\nPrivateTmp=no\n"
    if any(Path("/tmp") in (path, *path.parents) for path in HOST_PATHS)
    else ""
)

CAR_TOML = """[model]
path = "{model}"
[camera]
source = "synthetic"
[vesc]
port = "{port}"
[speed]
duty = {duty}
"""

# Run inside `unshare --pid --fork --mount`: the overlay, its mounts, the staged files, then systemd.
BOOT = r"""set -e
stage=$1 base=$2
mount -t tmpfs tmpfs "$base"
mkdir -p "$base/upper" "$base/work" "$base/root"
mount -t overlay overlay -o "lowerdir=/,upperdir=$base/upper,workdir=$base/work" "$base/root"
root=$base/root
mount --rbind /dev "$root/dev"
mount --rbind /sys "$root/sys"
mount -t proc proc "$root/proc"
mount -t tmpfs tmpfs "$root/run"
mount -t tmpfs tmpfs "$root/tmp"
shift 2
for path in "$@"; do  # this checkout, its venv and its Python, read-only, wherever they are mounted
    mkdir -p "$root$path" && mount --rbind "$path" "$root$path" && mount -o remount,bind,ro "$root$path"
done
cp -a "$stage/." "$root/"
chmod 755 "$root/root"  # the sandbox's copy: the edge user runs this machine's Python from there
chroot "$root" sh -c 'getent group input >/dev/null || groupadd --system input
  id edge >/dev/null 2>&1 || useradd --system --no-create-home --gid dialout edge'
exec chroot "$root" /usr/bin/env -i container=edge-sandbox /lib/systemd/systemd --system \
  --unit=edge-sandbox.target --log-target=console --show-status=no
"""


class CannotRunHere(Exception):
    """This machine cannot host the sandbox (exit status 2; a failed kill path is 1)."""


class Sandbox:
    """A systemd of its own (see the module's docstring); `run` runs a command inside it."""

    def __init__(self, stage: Path):
        self.stage = stage
        self.pid: int | None = None
        self.holders: list[subprocess.Popen] = []  # `edge-run arm`s started, each holding an ARM

    def __enter__(self) -> Sandbox:
        try:
            return self._boot()
        except BaseException:
            self.__exit__()
            raise

    def _boot(self) -> Sandbox:
        self.base = tempfile.mkdtemp(prefix="edge-systemd-root-")  # a tmpfs goes over it, in there
        self.log = tempfile.NamedTemporaryFile("w+", prefix="edge-systemd-log-")  # systemd's own log
        self.process = subprocess.Popen(
            ["unshare", "--pid", "--fork", "--mount", "--propagation", "private", "sh", "-c", BOOT, "boot",
             str(self.stage), self.base, *map(str, HOST_PATHS)],
            stdout=self.log, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            self.pid = _child_named(self.process.pid, "systemd")
            if self.pid and self.run("systemctl", "is-system-running", check=False).stdout.strip() in (
                "running",
                "degraded",
            ):
                return self
            if self.process.poll() is not None:
                raise CannotRunHere(f"the sandbox's systemd did not start: {self.journal()[-2000:]}")
            time.sleep(0.2)
        raise CannotRunHere("the sandbox's systemd did not come up within 30 s")

    def __exit__(self, *exc) -> None:
        if not hasattr(self, "process"):
            return
        # unshare's child (the boot script, then systemd) is the PID namespace's init: all of the
        # sandbox dies with it, its mounts with its mount namespace.
        subprocess.run(["pkill", "-KILL", "-P", str(self.process.pid)], check=False)
        self.process.wait()
        for holder in self.holders:
            holder.kill()
            holder.wait()
        os.rmdir(self.base)
        self.log.close()

    def path(self, inside: str) -> Path:
        """A path of the sandbox's, seen from here."""
        return Path(f"/proc/{self.pid}/root") / inside.lstrip("/")

    def journal(self) -> str:
        self.log.seek(0)
        return self.log.read()

    def run(self, *command: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["nsenter", "-t", str(self.pid), "-a", "-r", "-w", *command],
            capture_output=True, text=True, check=check, timeout=60,
        )  # fmt: skip

    def start(self, *command: str) -> subprocess.Popen:
        """A command in the sandbox, left running (e.g. `edge-run arm`, which holds the ARM)."""
        process = subprocess.Popen(
            ["nsenter", "-t", str(self.pid), "-a", "-r", "-w", *command],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.holders.append(process)
        return process

    def unit_pids(self) -> list[int]:
        """This machine's PIDs of every process in the unit (edge-run and its guard)."""
        pids = []
        for entry in Path("/proc").iterdir():
            try:
                if entry.name.isdigit() and "/edge-run.service" in (entry / "cgroup").read_text():
                    pids.append(int(entry.name))
            except OSError:
                continue
        return pids


def _child_named(parent: int, name: str) -> int | None:
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and (entry / "comm").read_text().strip() == name:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == parent:
                    return int(entry.name)
        except (OSError, IndexError, ValueError):
            continue
    return None


def stage(port: str) -> Path:
    """The files the sandbox gets on top of this machine's /: the unit, its drop-in, a target
    that starts nothing, the car's config."""
    directory = Path(tempfile.mkdtemp(prefix="edge-systemd-stage-"))
    directory.chmod(0o755)  # it is copied onto the sandbox's / with its mode
    units = directory / "etc/systemd/system"
    (units / "edge-run.service.d").mkdir(parents=True)
    shutil.copy(UNIT, units / "edge-run.service")
    (units / "edge-run.service.d/sandbox.conf").write_text(SANDBOX_DROP_IN.format(port=port))
    (units / "dev-sensors-vesc.device").symlink_to("/dev/null")  # masked: no udev here to announce it
    (units / "edge-sandbox.target").write_text("[Unit]\nDescription=edge sandbox\nDefaultDependencies=no\n")
    (directory / "etc/edge").mkdir(parents=True)
    (directory / "etc/edge/car.toml").write_text(CAR_TOML.format(model=MODEL, port=port, duty=DUTY))
    return directory


def drive(sandbox: Sandbox, wire: RawVesc) -> float:
    """Starts the unit, arms it, waits until it drives; returns when it first did."""
    # A real tty forgets edge-run's TIOCEXCL at its last close; this pty's far end stays open here.
    fcntl.ioctl(wire._slave, termios.TIOCNXCL)
    sandbox.run("systemctl", "reset-failed", "edge-run", check=False)
    if sandbox.run("systemctl", "start", "edge-run", check=False).returncode:
        shown = sandbox.run("systemctl", "show", "-p", "ExecMainStatus", "--value", "edge-run", check=False)
        if 200 <= int(shown.stdout.strip() or 0) <= 243:  # systemd could not set up the unit's sandbox here
            raise CannotRunHere("this machine cannot set up the unit as it asks:\n" + status(sandbox))
        raise SystemExit("edge-run did not start:\n" + status(sandbox))
    started = time.monotonic()
    if not wire.wait_for(lambda w: any(when > started for when, _, _ in w.messages), 30):
        raise SystemExit("edge-run did not talk to the VESC:\n" + status(sandbox))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # `edge-run arm` holds the ARM while it runs: in the background
        holder = sandbox.start(f"{VENV}/bin/edge-run", "arm", "--config", "/etc/edge/car.toml")
        try:
            if holder.wait(timeout=2.0) is not None:
                time.sleep(0.3)  # refused (warming up, not listening yet): ask again
                continue
        except subprocess.TimeoutExpired:
            break  # still running: it holds the ARM
    armed = time.monotonic()
    if not wire.wait_for(lambda w: any(d > 0 for d in w.duty_after(armed)), 30):
        raise SystemExit("edge-run did not drive after ARM:\n" + status(sandbox))
    return time.monotonic()


def status(sandbox: Sandbox) -> str:
    unit = sandbox.run("systemctl", "status", "--no-pager", "-l", "edge-run", check=False).stdout
    said = sandbox.run("tail", "-n", "15", "/run/edge-run.log", check=False).stdout
    return unit + "\nedge-run's output, the end:\n" + said


def wait_gone(sandbox: Sandbox, pids: list[int], timeout_s: float) -> float | None:
    """When the last of `pids` was gone (polled every ms), or None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(Path(f"/proc/{pid}").exists() and _alive(pid) for pid in pids):
            return time.monotonic()
        time.sleep(0.001)
    return None


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


HUNG = "/run/systemd/system/edge-run.service.d/hung.conf"


def kill_path(name: str, sandbox: Sandbox, wire: RawVesc) -> dict:
    hung = name == "final SIGKILL after TimeoutStopSec"
    if hung:  # an edge-run that does not end on the stop signal: it is sent as SIGURG, ignored
        sandbox.path(HUNG).parent.mkdir(parents=True, exist_ok=True)
        sandbox.path(HUNG).write_text("[Service]\nKillSignal=SIGURG\n")
        sandbox.run("systemctl", "daemon-reload")
    drive(sandbox, wire)
    pids = sandbox.unit_pids()
    began = time.monotonic()
    if hung:
        sandbox.run("systemctl", "stop", "--no-block", "edge-run")
    elif name == "systemctl kill -s KILL":
        sandbox.run("systemctl", "kill", "-s", "KILL", "edge-run")
    else:  # systemd-oomd: SIGKILL to every process of the cgroup, from outside systemd
        for pid in pids:
            os.kill(pid, 9)
    gone = wait_gone(sandbox, pids, STOP_TIMEOUT_S + 10)
    stopped = wire.first_stop_after(gone) if gone else None
    if gone and stopped is None and wire.wait_for(lambda w: w.first_stop_after(gone) is not None, 5):
        stopped = wire.first_stop_after(gone)
    time.sleep(4)  # systemd restarts the unit after 2 s (Restart=on-failure): it must not drive
    after = wire.duty_after_stop(gone) if stopped else []
    result = {
        "path": name,
        "processes": len(pids),
        "gone_after_s": None if gone is None else gone - began,
        "stop_after_gone_ms": None if stopped is None else (stopped - gone) * 1e3,
        "driving_after": sum(1 for duty in after if duty != 0),
        "state": sandbox.run("systemctl", "show", "-p", "ActiveState,SubState,NRestarts", "edge-run").stdout,
    }
    if stopped is None:
        result["status"] = status(sandbox)
    sandbox.run("systemctl", "stop", "edge-run", check=False)
    if hung:
        sandbox.path(HUNG).unlink()
        sandbox.run("systemctl", "daemon-reload")
    return result


def unit_cgroup(pid: int) -> Path:
    """The unit's cgroup v2 directory (where `systemctl freeze` writes `cgroup.freeze`)."""
    mounts = Path("/proc/self/mountinfo").read_text().splitlines()
    mount = next(line.split()[4] for line in mounts if line.split(" - ")[1].startswith("cgroup2 "))
    relative = next(
        line[3:] for line in Path(f"/proc/{pid}/cgroup").read_text().splitlines() if line[:3] == "0::"
    )
    return Path(mount + relative)


def freeze_path(sandbox: Sandbox, wire: RawVesc) -> dict:
    """Every process of the unit frozen for 2 s, then thawed: the unit's `cgroup.freeze`, which is
    what `systemctl freeze` writes (the sandbox has no D-Bus for systemctl to ask it by)."""
    drive(sandbox, wire)
    pids = sandbox.unit_pids()
    group = unit_cgroup(pids[0])
    began = time.monotonic()
    (group / "cgroup.freeze").write_text("1")
    while "frozen 1" not in (group / "cgroup.events").read_text():  # the kernel freezes asynchronously
        if time.monotonic() - began > 5:
            raise SystemExit("the unit's cgroup did not freeze within 5 s")
        time.sleep(0.001)
    frozen = time.monotonic()
    time.sleep(2.0)
    last = max(when for when, _, _ in wire.messages)
    thawed = time.monotonic()
    (group / "cgroup.freeze").write_text("0")
    time.sleep(3.0)
    result = {
        "path": "freeze",
        "processes": len(pids),
        "silent_after_ms": max(last - began, 0.0) * 1e3,  # what was already on its way
        "frozen_after_ms": (frozen - began) * 1e3,
        "messages_while_frozen": sum(1 for when, _, _ in wire.messages if frozen + 0.005 < when < thawed),
        "driving_after_thaw": sum(1 for duty in wire.duty_after(thawed) if duty != 0),
        "stopped_after_thaw": wire.first_stop_after(thawed) is not None,
    }
    said = sandbox.run(f"{VENV}/bin/edge-run", "status", "--config", "/etc/edge/car.toml", check=False)
    result["state"] = json.loads(said.stdout or "{}").get("state", said.stderr.strip())
    sandbox.run("systemctl", "stop", "edge-run", check=False)
    return result


def report(results: list[dict], systemd: str) -> str:
    lines = [
        "# The unit's four kill paths under a real systemd",
        "",
        f"Measured by `python -m tools.systemd_kill_paths` (also a test: tests/test_unit_under_systemd.py): "
        f"{systemd}, Linux {platform.release()} {platform.machine()}. The shipped unit "
        "(runtime/deploy/edge-run.service) with this drop-in for the sandbox:",
        "",
        "```ini",
        SANDBOX_DROP_IN.format(port="PTY").strip(),
        "```",
        "",
        "| kill path | processes in the unit | last one gone after | zero duty + neutral servo on the wire "
        "after the last process went | driving commands after it (the restarted unit included) |",
        "|---|---:|---:|---:|---:|",
    ]
    for result in results:
        if result["path"] == "freeze":
            continue
        gone = "never" if result["gone_after_s"] is None else f"{result['gone_after_s']:.2f} s"
        stop = "none" if result["stop_after_gone_ms"] is None else f"{result['stop_after_gone_ms']:.0f} ms"
        lines.append(
            f"| {result['path']} | {result['processes']} | {gone} | {stop} | {result['driving_after']} |"
        )
    for result in results:
        if result["path"] != "freeze":
            continue
        lines += [
            "",
            "**Frozen** (every process of the unit, the guard too, stopped for 2 s through the unit's "
            "`cgroup.freeze`, as `systemctl freeze` does): the last message on the wire "
            f"{result['silent_after_ms']:.0f} ms after the freeze began (frozen after "
            f"{result['frozen_after_ms']:.0f} ms), {result['messages_while_frozen']} while frozen, so "
            "the VESC's own timeout (250 ms, which edge-run requires) stops the car; thawed: "
            f"{result['driving_after_thaw']} driving commands in 3 s, a stop "
            f"{'written' if result['stopped_after_thaw'] else 'not written'}, and edge-run says: "
            f'"{result["state"]}"',
        ]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the report here too (markdown)")
    args = parser.parse_args()
    missing = [name for name in ("systemctl", "unshare", "nsenter") if not shutil.which(name)]
    if os.geteuid() != 0 or missing or not Path("/lib/systemd/systemd").exists():
        print(f"needs root, systemd, unshare and nsenter (missing: {missing or 'root'})", file=sys.stderr)
        return 2
    if (
        "overlay" not in Path("/proc/filesystems").read_text()
        or "cgroup2" not in Path("/proc/mounts").read_text()
    ):
        print("needs overlayfs and a cgroup v2 hierarchy", file=sys.stderr)
        return 2
    systemd = subprocess.run(["systemctl", "--version"], capture_output=True, text=True).stdout.split("\n")[0]
    results = []
    with RawVesc() as wire:
        port = os.ttyname(wire._slave)
        os.chown(port, -1, 20)  # dialout, the unit's group
        os.chmod(port, 0o660)
        staged = stage(port)
        try:
            with Sandbox(staged) as sandbox:
                for name in ("final SIGKILL after TimeoutStopSec", "systemctl kill -s KILL", "systemd-oomd"):
                    results.append(kill_path(name, sandbox, wire))
                    print(results[-1], flush=True)
                results.append(freeze_path(sandbox, wire))
                print(results[-1], flush=True)
        except CannotRunHere as error:
            print(error, file=sys.stderr)
            return 2
        finally:
            shutil.rmtree(staged)
    text = report(results, systemd)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    bad = [r["path"] for r in results if r.get("stop_after_gone_ms") is None and r["path"] != "freeze"]
    bad += [r["path"] for r in results if r.get("driving_after") or r.get("driving_after_thaw")]
    bad += [r["path"] for r in results if r.get("messages_while_frozen")]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
