"""`edge-run --record DIR`: raw framesets and the commands actually sent, as episodes
(format in edge.episodes). Chunks are written by a thread; if the disk falls behind, frames
are dropped from the recording (and counted), never held up in the loop. A write that fails (a
full disk, a pulled USB stick) ends the recording: `failure` says why (the loop then ends the
drive: recording was asked for), the thread goes on taking chunks without writing them, and
leaving never waits for it for long.

Every frame says who drove it (the model, or a person who took over) and what the model asked;
the episode says where each takeover began and ended, what a person dropped as a bad take
(`drop_last`), and, at the end, whether the recording holds what it should (`integrity`)."""

from __future__ import annotations

import json
import math
import queue
import secrets
import threading
import time
from pathlib import Path

import numpy as np

from edge.episodes import (
    DRIVER_FIELDS,
    DRIVER_MODEL,
    DRIVER_PERSON,
    FIELDS,
    FORMAT,
    FORMAT_VERSION,
    VESC_FIELDS,
)
from runtime.frames import Frameset, SourceInfo
from runtime.vesc import Command
from runtime.vesc_protocol import Values

CHUNK_FRAMES = 32
EXIT_WAIT_S = 30.0  # at most this long for the writer to finish when the recording ends
FPS_REACHED = 0.9  # a live recording below this share of the camera's rate fails its check
GAPS_ALLOWED = 0.05  # and one that lost more than this share of the frames between them
NO_VALUES = (np.nan, np.nan, np.nan)


def _depth_camera(info: SourceInfo) -> dict:
    """Where depth is unaligned, what aligns it later: the depth camera's intrinsics and its
    extrinsics to color (rotation row-major, translation in metres)."""
    if info.depth_intrinsics is None or info.depth_to_color_m is None:
        return {}
    rotation, translation = info.depth_to_color_m
    return {
        "depth_intrinsics": info.depth_intrinsics.to_dict(),
        "depth_extrinsics": {"rotation": list(rotation), "translation_m": list(translation)},
    }


class EpisodeRecorder:
    """Entering the context creates the episode directory (`directory`) and the writer
    thread; `write()` takes each frameset with the command sent; leaving writes the last
    chunk and `episode.json` (with `meta`, which may be added to before then)."""

    def __init__(
        self, root: str | Path, info: SourceInfo, driver: str, extra: dict | None = None, labels: str = "sent"
    ):
        self.root, self.info = Path(root), info
        self.directory: Path | None = None
        self.meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "source": info.name,
            "width": info.width,
            "height": info.height,
            "fps": info.fps,
            "has_depth": info.has_depth,
            "depth_units_m": info.depth_units_m,
            "depth_aligned_to_color": info.depth_aligned_to_color,
            "intrinsics": info.intrinsics.to_dict() if info.intrinsics else None,
            **_depth_camera(info),
            "driver": driver,
            "labels": labels,
            **(extra or {}),
        }
        self.meta.update(takeovers_ms=[], dropped_ms=[])
        self.person_drives = driver == "human"  # a person at the wheel for the whole drive
        self.frames = self.chunks = self.dropped = 0
        self.failure = ""  # why recording stopped, once a write failed
        self._pending: list = []
        self._first_ms = self._last_ms = math.nan
        self._last_number, self._gaps, self._taken_over = None, 0, False
        self._depth_written = False

    def __enter__(self) -> EpisodeRecorder:
        self.root.mkdir(parents=True, exist_ok=True)
        # The time, and a random tag: recorders started in the same second into different
        # directories (two generators, two cars) still name their episodes apart when the
        # directories are merged into one dataset.
        stamp, suffix = time.strftime("episode-%Y%m%d-%H%M%S") + f"-{secrets.token_hex(3)}", 1
        while True:  # mkdir decides, not a check before it: two recorders may start at once
            self.directory = self.root / (stamp if suffix == 1 else f"{stamp}-{suffix}")
            try:
                self.directory.mkdir()
                break
            except FileExistsError:
                suffix += 1
        self.meta["started"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self._queue: queue.Queue = queue.Queue(maxsize=4)
        self._thread = threading.Thread(target=self._write, name="recorder", daemon=True)
        self._thread.start()
        self._write_meta()
        return self

    def write(
        self,
        frameset: Frameset,
        steering_rad: float,
        command: Command | None,
        values: Values | None = None,
        model_steering_rad: float = math.nan,
        person: bool = False,
    ) -> None:
        """One frameset with the command sent for it (or the expert's label: with labels
        "expert", or where the frameset carries one), the VESC's last report (`values`), what
        the model asked and whether a person drove this frame (took over from the model, or
        drives the whole recording)."""
        if math.isfinite(frameset.label_rad):  # an expert labels the frame (the simulator's DAgger)
            steering_rad, self.meta["labels"] = frameset.label_rad, "expert"
        servo = command.servo if command else np.nan
        duty = command.duty if command else 0.0
        erpm = command.erpm if command else 0.0
        vesc = (values.voltage_in_v, values.erpm, values.current_motor_a) if values else NO_VALUES
        person = person or self.person_drives
        self._pending.append((frameset, steering_rad, servo, duty, erpm, *vesc,
                              DRIVER_PERSON if person else DRIVER_MODEL, model_steering_rad))  # fmt: skip
        self._track(frameset, person)
        if len(self._pending) >= CHUNK_FRAMES:
            self._hand_over()

    def _track(self, frameset: Frameset, person: bool) -> None:
        """The takeovers, the time span and the frame-number gaps, as frames come."""
        stamp = frameset.timestamp_ms
        if self._last_number is not None:
            self._gaps += max(frameset.frame_number - self._last_number - 1, 0)
        self._last_number = frameset.frame_number
        self._first_ms = stamp if math.isnan(self._first_ms) else self._first_ms
        if person and not self.person_drives and not self._taken_over:
            self.meta["takeovers_ms"].append([stamp, stamp])  # a person takes over
        if person and not self.person_drives:
            self.meta["takeovers_ms"][-1][1] = stamp
        self._taken_over, self._last_ms = person, stamp

    def drop_last(self, seconds: float) -> str:
        """The last `seconds` of the recording marked as a bad take: kept on disk, left out of
        every dataset built from it. What was dropped, for the person."""
        if math.isnan(self._last_ms):
            return "nothing recorded yet to drop"
        start = max(self._last_ms - 1000.0 * seconds, self._first_ms)
        self.meta["dropped_ms"].append([start, self._last_ms])
        return f"dropped the last {(self._last_ms - start) / 1000:.1f} s of the recording (a bad take)"

    def _hand_over(self) -> None:
        batch, self._pending = self._pending, []
        try:
            self._queue.put_nowait(batch)
        except queue.Full:
            self.dropped += len(batch)

    def __exit__(self, *exc) -> None:
        if self._pending:
            self._hand_over()
        try:
            self._queue.put(None, timeout=EXIT_WAIT_S)
        except queue.Full:
            pass  # the writer is stuck in a write: it is a daemon, and the episode says so below
        self._thread.join(timeout=EXIT_WAIT_S)
        if self._thread.is_alive() and not self.failure:
            self.failure = f"recording to {self.directory}: its writer did not finish in {EXIT_WAIT_S:g} s"
        self.meta["integrity"] = self.integrity()
        try:
            self._write_meta()
        except OSError as error:
            self.failure = self.failure or f"recording to {self.directory} failed: {error}"

    def integrity(self) -> dict:
        """The recording's check of itself: frames written, the fps reached against the
        camera's (live sources only), frames missing between them (frame-number gaps) and lost
        to a slow disk, whether depth is there as uint16 in the camera's units, and what is
        wrong (`problems`, empty when `ok`)."""
        span_s = (self._last_ms - self._first_ms) / 1000.0
        fps = (self.frames + self.dropped - 1) / span_s if span_s > 0 else math.nan
        problems = [self.failure] if self.failure else []
        if not self.frames:
            problems.append("no frame was written")
        if self.info.realtime and fps < FPS_REACHED * self.info.fps:
            problems.append(f"only {fps:.1f} of the camera's {self.info.fps:g} fps were recorded")
        if self.dropped:
            problems.append(f"{self.dropped} frames lost to a disk that fell behind")
        if self.info.realtime and self._gaps > GAPS_ALLOWED * max(self.frames, 1):
            problems.append(f"{self._gaps} frames missing between those recorded (frame-number gaps)")
        if self.info.has_depth and not self._depth_written:
            problems.append("the source has depth, but no depth was recorded")
        return {
            "ok": not problems, "frames": self.frames, "fps": round(fps, 2), "camera_fps": self.info.fps,
            "frame_gaps": self._gaps, "lost_to_disk": self.dropped,
            "depth": f"uint16, {self.info.depth_units_m:g} m units" if self._depth_written else "none",
            "problems": problems,
        }  # fmt: skip

    def integrity_line(self) -> str:
        """One line for the person: what was recorded where, and whether it passed its check."""
        check = self.meta.get("integrity") or self.integrity()
        where = f"{check['frames']} frames to {self.directory}"
        if check["ok"]:
            rate = f"{check['fps']:g} of {check['camera_fps']:g} fps"
            return f"edge-run: recorded {where}: {rate}, depth {check['depth']}, OK"
        return f"edge-run: recorded {where}: FAILED its check: {'; '.join(check['problems'])}"

    def _write(self) -> None:
        while (batch := self._queue.get()) is not None:
            if self.failure:
                self.dropped += len(batch)
                continue  # taken and let go: the loop's hand-over never waits
            try:
                self._write_chunk(batch)
            except Exception as error:  # noqa: BLE001 - whatever failed, the recording is over
                self.failure = f"recording to {self.directory} failed: {error}"
                self.dropped += len(batch)

    def _write_chunk(self, batch: list) -> None:
        arrays = {
            "rgb": np.stack([item[0].rgb for item in batch]),
            "frame_number": np.array([item[0].frame_number for item in batch], np.int64),
            "timestamp_ms": np.array([item[0].timestamp_ms for item in batch], np.float64),
        }
        if batch[0][0].depth is not None:
            arrays["depth"] = np.stack([item[0].depth for item in batch])
            self._depth_written = arrays["depth"].dtype == np.uint16
        for index, name in enumerate(FIELDS[2:] + VESC_FIELDS, start=1):
            arrays[name] = np.array([item[index] for item in batch], np.float32)
        driver, asked = (len(FIELDS) - 2 + len(VESC_FIELDS) + 1 + k for k in (0, 1))
        arrays[DRIVER_FIELDS[0]] = np.array([item[driver] for item in batch], np.uint8)
        arrays[DRIVER_FIELDS[1]] = np.array([item[asked] for item in batch], np.float32)
        # Uncompressed: zlib at 60 MB/s of raw frames would need a core of its own.
        np.savez(self.directory / f"chunk-{self.chunks:05d}.npz", **arrays)
        self.chunks += 1
        self.frames += len(batch)

    def _write_meta(self) -> None:
        meta = {**self.meta, "frames": self.frames, "chunks": self.chunks, "dropped": self.dropped}
        (self.directory / "episode.json").write_text(json.dumps(meta, indent=2))
