"""Telemetry ring buffer, its file and the summary line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.telemetry import CHUNK_ROWS, Telemetry, read_telemetry, summary_line


def fill(telemetry: Telemetry, count: int) -> None:
    for index in range(count):
        row = telemetry.row()
        row["frame_number"] = index + 1
        row["total_ms"] = 2.0 + (index % 10) * 0.1
        row["infer_ms"] = 1.5
        row["drops"] = 1 if index % 100 == 0 else 0
        row["armed"] = 1
        telemetry.commit()


def test_rows_reach_the_file_in_order_across_ring_wraps(tmp_path):
    path = tmp_path / "telemetry.bin"
    count = 5 * CHUNK_ROWS + 17
    with Telemetry(path, capacity=2 * CHUNK_ROWS) as telemetry:
        fill(telemetry, count)
    rows = read_telemetry(path)
    assert list(rows["frame_number"]) == list(range(1, count + 1))


def test_recent_returns_the_last_rows_oldest_first():
    telemetry = Telemetry(capacity=CHUNK_ROWS)
    fill(telemetry, CHUNK_ROWS + 10)
    assert list(telemetry.recent(20)["frame_number"]) == list(range(CHUNK_ROWS - 9, CHUNK_ROWS + 11))


def test_summary_line_reports_fps_latency_drops_and_state():
    telemetry = Telemetry()
    fill(telemetry, 300)
    line = summary_line(telemetry.recent(300), seconds=10.0, stalls=2)
    assert line.startswith(" 30.0 fps")
    assert "p99  2.90" in line and "drops 3" in line and "stalls 2" in line and "ARMED" in line
    assert "no frames" in summary_line(np.zeros(0, telemetry.rows.dtype), 1.0, 0)


def test_the_status_line_and_the_dashboard_say_how_old_frames_were_when_their_commands_went_out():
    from runtime.arming import Arming
    from runtime.config import SpeedSettings, SteeringSettings
    from runtime.control import Control
    from runtime.dashboard import Dashboard, Preview
    from runtime.vesc import Vesc

    telemetry = Telemetry()
    fill(telemetry, 60)
    ages = np.arange(60, dtype=np.float32) % 10 + 20.0  # 20 … 29 ms
    for index in range(60):
        telemetry.rows[index]["frame_age_ms"] = ages[index]
        telemetry.rows[index]["host_s"] = index / 30
    line = summary_line(telemetry.recent(60), seconds=2.0, stalls=0)
    assert "frame→cmd p50  24.5 p99  29.0 ms" in line
    telemetry.rows["frame_age_ms"][:60] = np.nan  # a recording: nobody knows
    assert "frame→cmd" not in summary_line(telemetry.recent(60), seconds=2.0, stalls=0)
    telemetry.rows["frame_age_ms"][:60] = ages
    with Vesc(None, SteeringSettings(), SpeedSettings()) as vesc:
        control = Control(Arming(True, 0), vesc)
        board = Dashboard("127.0.0.1:0", control, telemetry, Preview(), {}, token="x" * 12, say=print)
        state = json.loads(board.state_json(30))
    last_second = ages[29:]  # the rows within a second of the last
    expected = [np.percentile(last_second, 50), np.percentile(last_second, 99)]
    assert state["frame_to_command_ms"] == pytest.approx(expected, abs=0.01)
    assert state["series"]["frame_ms"][:3] == [20.0, 21.0, 22.0]
