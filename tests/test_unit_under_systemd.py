"""The shipped systemd unit under a real systemd (`tools/systemd_kill_paths`, a sandbox of its
own): each way systemd ends the whole unit, edge-run's guard with it — the final SIGKILL after
TimeoutStopSec, `systemctl kill -s KILL`, systemd-oomd's kill of the cgroup — ends in zero duty
and the neutral servo on the wire, with no driving command after it (the restarted unit
included), and a frozen unit is silent on the wire and does not drive again when thawed. Skipped
where the sandbox cannot run (it needs root, systemd, unshare, overlayfs and cgroup v2)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_every_way_systemd_ends_the_unit_stops_the_car_and_a_thawed_unit_stays_stopped():
    run = subprocess.run([sys.executable, "-m", "tools.systemd_kill_paths"], cwd=ROOT, capture_output=True,
                         text=True, timeout=400)  # fmt: skip
    if run.returncode == 2:
        pytest.skip(run.stderr.strip()[-300:])
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    for path in ("final SIGKILL after TimeoutStopSec", "systemctl kill -s KILL", "systemd-oomd"):
        assert f"| {path} | 2 |" in run.stdout  # edge-run and its guard, both killed
    assert "0 while frozen" in run.stdout and "thawed: 0 driving commands" in run.stdout
