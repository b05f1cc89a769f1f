"""systemd's notification protocol: READY, then watchdog pings at half the period."""

from __future__ import annotations

import socket

from runtime.systemd import Notifier


def test_ready_and_watchdog_pings_reach_the_notify_socket(tmp_path):
    path = tmp_path / "notify"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(path))
    listener.settimeout(1.0)
    clock = [0.0]
    notifier = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000"}, clock=lambda: clock[0])
    notifier.ready("disarmed")
    assert listener.recv(100) == b"READY=1\nSTATUS=disarmed"
    sent = []
    for step in range(100):  # 100 steps over 5 s: pings every 2 s (half of WatchdogSec=4)
        clock[0] = step * 0.05
        notifier.alive()
    listener.settimeout(0.1)
    try:
        while True:
            sent.append(listener.recv(100))
    except TimeoutError:
        pass
    assert sent == [b"WATCHDOG=1"] * 3  # at 0, 2 and 4 s
    notifier.close()
    assert listener.recv(100) == b"STOPPING=1"


def test_outside_systemd_it_does_nothing():
    notifier = Notifier({})
    assert not notifier.active
    notifier.ready()
    notifier.alive()
    notifier.close()
