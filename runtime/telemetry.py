"""Per-step telemetry in a preallocated ring buffer, flushed in chunks by a writer thread,
and a periodic one-line summary. Nothing per frame but a row assignment."""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

import numpy as np

ROW = np.dtype(
    [
        ("frame_number", "<i8"),
        ("timestamp_ms", "<f8"),  # device clock
        ("host_s", "<f8"),  # host clock (time.perf_counter) when the command bytes were written
        ("wait_ms", "<f4"),  # waiting for the frameset
        ("infer_ms", "<f4"),  # preprocessing + inference (one onnxruntime call)
        ("write_ms", "<f4"),  # serial write
        ("total_ms", "<f4"),  # frameset available → command bytes written
        ("frame_age_ms", "<f4"),  # the frame taken (its own timestamp) → command bytes written; NaN unknown
        ("steering_rad", "<f4"),
        ("servo", "<f4"),
        ("duty", "<f4"),
        ("drops", "<i4"),  # frames missed before this one (frame-number gap)
        ("armed", "u1"),  # the car could move at this step
        ("stops", "<i4"),  # stops so far (the loop's, the watchdog's, a person's, …)
        ("vesc_voltage_v", "<f4"),  # the VESC's last COMM_GET_VALUES reply (NaN before the first)
        ("vesc_erpm", "<f4"),
        ("vesc_current_a", "<f4"),
        ("vesc_fault", "u1"),
    ]
)
CHUNK_ROWS = 256


class Telemetry:
    """`row()` hands out the next row to fill; `commit()` closes it.

    With a `path`, entering the context creates `<path>` (raw rows, dtype in `<path>.json`) and
    a background thread that appends full chunks; leaving it writes the rest. Without a path
    the ring buffer alone keeps the last `capacity` rows. `read_telemetry(path)` gives the
    file back as a structured array.
    """

    def __init__(self, path: str | Path | None = None, capacity: int = 8 * CHUNK_ROWS):
        self.rows = np.zeros(capacity, ROW)
        self.count = 0
        self.path = Path(path) if path else None
        self.failure = ""  # why writing the file stopped (a full disk), once it did
        self._queue: queue.Queue | None = None

    def __enter__(self) -> Telemetry:
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_bytes(b"")
            self.path.with_name(self.path.name + ".json").write_text(json.dumps({"dtype": ROW.descr}))
            self._queue = queue.Queue()
            self._writer = threading.Thread(target=self._write_chunks, name="telemetry", daemon=True)
            self._writer.start()
        return self

    def row(self):
        return self.rows[self.count % len(self.rows)]

    def commit(self) -> None:
        self.count += 1
        if self._queue is not None and self.count % CHUNK_ROWS == 0:
            start = (self.count - CHUNK_ROWS) % len(self.rows)
            self._queue.put(self.rows[start : start + CHUNK_ROWS].copy())

    def recent(self, count: int) -> np.ndarray:
        """The last `count` committed rows (at most the capacity), oldest first."""
        count = min(count, self.count, len(self.rows))
        end = self.count % len(self.rows)
        if end >= count:
            return self.rows[end - count : end]
        return np.concatenate((self.rows[len(self.rows) - (count - end) :], self.rows[:end]))

    def __exit__(self, *exc) -> None:
        if self._queue is None:
            return
        tail = self.count % CHUNK_ROWS
        if tail:
            self._queue.put(self.recent(tail).copy())
        self._queue.put(None)
        self._writer.join(timeout=5)
        self._queue = None

    def _write_chunks(self) -> None:
        """Appends the chunks as they come; after a failed write it takes them without writing
        (`failure` says why: the loop ends the drive), so nothing ever waits on it."""
        try:
            with open(self.path, "ab") as file:
                while (chunk := self._queue.get()) is not None:
                    chunk.tofile(file)
                    file.flush()
        except Exception as error:  # noqa: BLE001 - whatever failed, the file is no longer written
            self.failure = f"telemetry to {self.path} failed: {error}"
            while self._queue.get() is not None:
                pass


def read_telemetry(path: str | Path) -> np.ndarray:
    path = Path(path)
    meta = json.loads(path.with_name(path.name + ".json").read_text())
    dtype = np.dtype([tuple(field) for field in meta["dtype"]])
    return np.fromfile(path, dtype=dtype)


def frame_to_command(rows: np.ndarray) -> tuple[float, float] | None:
    """p50 and p99 of how old the frames were when their commands went out (ms), or None where
    no row knows (a recording, the simulator)."""
    ages = rows["frame_age_ms"]
    ages = ages[np.isfinite(ages)]
    if not len(ages):
        return None
    return float(np.percentile(ages, 50)), float(np.percentile(ages, 99))


def summary_line(rows: np.ndarray, seconds: float, stalls: int, state: str = "") -> str:
    """fps, latency percentiles, drops, battery, state: one line for stdout or the journal.
    `state` is the arming status (default: ARMED or disarmed from the last row)."""
    if len(rows) == 0:
        return f"no frames in the last {seconds:.1f} s; stalls {stalls}"
    total = rows["total_ms"]
    infer = rows["infer_ms"]
    state = state or ("ARMED" if rows["armed"][-1] else "disarmed")
    voltage = rows["vesc_voltage_v"][-1]
    battery = f" | {voltage:.1f} V" if np.isfinite(voltage) else ""
    age = frame_to_command(rows)
    frame = f" | frame→cmd p50 {age[0]:5.1f} p99 {age[1]:5.1f} ms" if age else ""
    return (
        f"{len(rows) / seconds:5.1f} fps | e2e p50 {np.percentile(total, 50):5.2f} "
        f"p99 {np.percentile(total, 99):5.2f} ms{frame} | infer p50 {np.percentile(infer, 50):5.2f} ms | "
        f"drops {int(rows['drops'].sum())} | stalls {stalls} | steer {rows['steering_rad'][-1]:+.3f} rad "
        f"| duty {rows['duty'][-1]:.3f}{battery} | {state}"
    )


class Summaries:
    """`due(now_s, stalls, state)` once a step: every `every_s` (0: never) one summary line of
    the rows since the last, said with `say`."""

    def __init__(self, telemetry: Telemetry, every_s: float, say, now_s: float):
        self.telemetry, self.every_s, self.say = telemetry, every_s, say
        self._from, self._next_s = 0, now_s + every_s

    def due(self, now_s: float, stalls: int, state: str) -> None:
        if not self.every_s or now_s < self._next_s:
            return
        self.say(
            summary_line(
                self.telemetry.recent(self.telemetry.count - self._from), self.every_s, stalls, state
            )
        )
        self._from, self._next_s = self.telemetry.count, now_s + self.every_s
