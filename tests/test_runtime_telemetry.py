"""Telemetry ring buffer, its file and the summary line."""

from __future__ import annotations

import numpy as np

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
