"""The guard: a tiny process apart from edge-run that stops the car when edge-run cannot.

What no handler inside edge-run can catch (SIGKILL, the OOM killer, a crash in native code, a
frozen process: SIGSTOP, a GIL held by a C call, a swap storm) still ends in a stop: the guard
holds a duplicate of the VESC's serial descriptor and the stop bytes, encoded once, and writes
them when
- its heartbeat pipe from edge-run reaches end of file (edge-run is gone, however it ended), or
- the last heartbeat said "driving" and is older than `stale_ms` (edge-run is frozen).
It counts every stop of the second kind in a shared word that edge-run reads before each
command it writes (counted before the stop is written, so that edge-run sees it as early as it
can): once the guard has stopped the car, edge-run does not drive again until a person arms it.
A second word says whether the last heartbeat the guard read was "driving": edge-run writes no
driving command until the guard has acknowledged so (`heard_driving`), so there is never a
moving car that the guard does not watch. A third says when the guard last looked (it looks at
least every 0.1 s): a guard that is gone or frozen (SIGSTOP) lets no driving command out,
and one silent for SILENT_S is a lost safety layer (`responsive`).

This file is also the guard's program: it runs as `python -I guard.py …` and imports nothing
but the standard library, so it starts in a few tens of milliseconds and needs no memory to
speak of.
"""

from __future__ import annotations

import mmap
import os
import select
import signal
import struct
import subprocess
import sys
import termios
import time

DRIVING, IDLE = b"D", b"I"  # heartbeats: the car may move / the car is stopped and stays so
# uint32 fired count, uint32 ready flag, uint32 "the last beat said driving", float64 the
# monotonic time the guard last looked (CLOCK_MONOTONIC: the same clock in both processes)
SHARED_SIZE = 20
START_TIMEOUT_S = 3.0
SILENT_S = 0.5  # a guard that has not looked for this long is stopped or frozen


class GuardLost(Exception):
    """The guard process is gone."""


class Guard:
    """Edge-run's side: start the guard for serial descriptor `fd` (entering the context),
    `beat(driving)` once per loop step, read `fired`; leaving ends the guard (end of file on its
    pipe: it sends the stop once more and exits)."""

    def __init__(self, fd: int, stop_bytes: bytes, stale_ms: float):
        self.fd, self.stop_bytes, self.stale_ms = fd, stop_bytes, stale_ms
        self.process: subprocess.Popen | None = None
        self._pipe: int | None = None
        self._shared: mmap.mmap | None = None
        self._old_since: float | None = None  # when its stamp was first found old

    def __enter__(self) -> Guard:
        shared_fd = os.memfd_create("edge-run-guard")
        os.ftruncate(shared_fd, SHARED_SIZE)
        self._shared = mmap.mmap(shared_fd, SHARED_SIZE)
        read_end, self._pipe = os.pipe()
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-I", __file__, str(self.fd), str(read_end), str(shared_fd),
                 str(self.stale_ms), self.stop_bytes.hex()],
                pass_fds=(self.fd, read_end, shared_fd),
                start_new_session=True,  # no terminal signals (Ctrl-C, a dropped SSH session)
                stdin=subprocess.DEVNULL,
            )  # fmt: skip
        finally:
            os.close(read_end)
            os.close(shared_fd)
        os.set_blocking(self._pipe, False)
        deadline = time.monotonic() + START_TIMEOUT_S
        while struct.unpack_from("<I", self._shared, 4)[0] != 1:
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise GuardLost("the guard process did not start")
            time.sleep(0.002)
        return self

    def __exit__(self, *exc) -> None:
        if self._pipe is not None:
            os.close(self._pipe)
            self._pipe = None
        if self.process is not None:
            try:
                self.process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self._shared is not None:
            self._shared.close()
            self._shared = None

    def beat(self, driving: bool) -> None:
        """Raises GuardLost when the guard is gone (its pipe is closed)."""
        try:
            os.write(self._pipe, DRIVING if driving else IDLE)
        except BlockingIOError:
            pass  # the pipe is full: the guard has not read for a while, and will see a beat
        except BrokenPipeError:
            raise GuardLost("the guard process is gone") from None

    @property
    def fired(self) -> int:
        """How many times the guard stopped the car because edge-run was frozen."""
        return struct.unpack_from("<I", self._shared, 0)[0]

    @property
    def heard_driving(self) -> bool:
        """The guard has read a "driving" heartbeat as the last one (and watches for a freeze)."""
        return struct.unpack_from("<I", self._shared, 8)[0] == 1

    def wait_heard_driving(self, within_s: float) -> bool:
        """After `beat(True)`: whether the guard acknowledged it within `within_s`."""
        deadline = time.monotonic() + within_s
        while not self.heard_driving:
            if time.monotonic() > deadline or not self.alive:
                return False
            time.sleep(0.0002)
        return True

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def responsive(self) -> bool:
        """Alive, and it looked within SILENT_S (not stopped, not frozen). A stamp found old is
        given SILENT_S / 2 more: after a pause of the whole machine (a VM's host busy elsewhere)
        edge-run may look before the guard has run again."""
        now = time.monotonic()
        if not self.alive:
            return False
        if now - struct.unpack_from("<d", self._shared, 12)[0] <= SILENT_S:
            self._old_since = None
            return True
        self._old_since = self._old_since or now
        return now - self._old_since < SILENT_S / 2


def _send_stop(fd: int, stop: bytes, within_s: float = 0.5) -> bool:
    """Discards what is still queued for the VESC (older commands) and writes the stop; False
    when the port is gone or stays full for `within_s`."""
    try:
        termios.tcflush(fd, termios.TCOFLUSH)
    except termios.error:
        pass  # not a terminal (a test's pipe): nothing queued to discard
    deadline = time.monotonic() + within_s
    while stop:
        try:
            stop = stop[os.write(fd, stop) :]
        except BlockingIOError:  # pyserial's descriptor is non-blocking
            if time.monotonic() > deadline:
                return False
            select.select([], [fd], [], 0.01)
        except OSError:
            return False  # the port is gone: nothing more the guard can do
    return True


def _guard(serial_fd: int, pipe: int, shared: mmap.mmap, stale_s: float, stop: bytes) -> None:
    # A service stop signals the whole group: the guard keeps watching until edge-run is gone.
    for signum in (
        signal.SIGTERM,
        signal.SIGINT,
        signal.SIGHUP,
        signal.SIGQUIT,
        signal.SIGUSR1,
        signal.SIGUSR2,
        signal.SIGALRM,
    ):
        signal.signal(signum, signal.SIG_IGN)  # fmt: skip
    struct.pack_into("<d", shared, 12, time.monotonic())
    struct.pack_into("<I", shared, 4, 1)  # ready
    last_beat_s, driving, stopped_at_s = time.monotonic(), False, None
    while True:  # it looks at least every 0.1 s (SILENT_S / 5), whatever stale_s is (5 s in the simulator)
        readable, _, _ = select.select([pipe], [], [], min(stale_s / 4, SILENT_S / 5))
        now = time.monotonic()
        struct.pack_into("<d", shared, 12, now)  # still looking
        if readable:
            data = os.read(pipe, 4096)
            if not data:  # end of file: edge-run is gone
                _send_stop(serial_fd, stop)
                return
            last_beat_s, driving, stopped_at_s = now, data[-1:] == DRIVING, None
            struct.pack_into("<I", shared, 8, 1 if driving else 0)
            continue
        if not driving or now - last_beat_s <= stale_s:
            continue
        if stopped_at_s is None:  # frozen while the car may move: say so, and stop it
            struct.pack_into("<I", shared, 8, 0)
            struct.pack_into("<I", shared, 0, struct.unpack_from("<I", shared, 0)[0] + 1)
            _send_stop(serial_fd, stop)
            stopped_at_s = now
        elif now - stopped_at_s > stale_s:  # still frozen: again, in case a byte was lost
            _send_stop(serial_fd, stop)
            stopped_at_s = now


if __name__ == "__main__":
    serial_fd, pipe, shared_fd = (int(argument) for argument in sys.argv[1:4])
    shared = mmap.mmap(shared_fd, SHARED_SIZE)
    _guard(serial_fd, pipe, shared, float(sys.argv[4]) / 1000.0, bytes.fromhex(sys.argv[5]))
