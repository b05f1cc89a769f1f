"""`edge-run --record DIR`: raw framesets and the commands actually sent, as episodes
(format in edge.episodes). Chunks are written by a thread; if the disk falls behind, frames
are dropped from the recording (and counted), never held up in the loop. A write that fails (a
full disk, a pulled USB stick) ends the recording: `failure` says why (the loop then ends the
drive: recording was asked for), the thread goes on taking chunks without writing them, and
leaving never waits for it for long."""

from __future__ import annotations

import json
import queue
import secrets
import threading
import time
from pathlib import Path

import numpy as np

from edge.episodes import FIELDS, FORMAT, FORMAT_VERSION, VESC_FIELDS
from runtime.frames import Frameset, SourceInfo
from runtime.vesc import Command
from runtime.vesc_protocol import Values

CHUNK_FRAMES = 32
EXIT_WAIT_S = 30.0  # at most this long for the writer to finish when the recording ends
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

    def __init__(self, root: str | Path, info: SourceInfo, driver: str, extra: dict | None = None):
        self.root = Path(root)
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
            **(extra or {}),
        }
        self.frames = self.chunks = self.dropped = 0
        self.failure = ""  # why recording stopped, once a write failed
        self._pending: list = []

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
        self, frameset: Frameset, steering_rad: float, command: Command | None, values: Values | None = None
    ) -> None:
        """One frameset with the command sent for it and the VESC's last report (`values`)."""
        servo = command.servo if command else np.nan
        duty = command.duty if command else 0.0
        erpm = command.erpm if command else 0.0
        vesc = (values.voltage_in_v, values.erpm, values.current_motor_a) if values else NO_VALUES
        self._pending.append((frameset, steering_rad, servo, duty, erpm, *vesc))
        if len(self._pending) >= CHUNK_FRAMES:
            self._hand_over()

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
        try:
            self._write_meta()
        except OSError as error:
            self.failure = self.failure or f"recording to {self.directory} failed: {error}"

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
        for index, name in enumerate(FIELDS[2:] + VESC_FIELDS, start=1):
            arrays[name] = np.array([item[index] for item in batch], np.float32)
        # Uncompressed: zlib at 60 MB/s of raw frames would need a core of its own.
        np.savez(self.directory / f"chunk-{self.chunks:05d}.npz", **arrays)
        self.chunks += 1
        self.frames += len(batch)

    def _write_meta(self) -> None:
        meta = {**self.meta, "frames": self.frames, "chunks": self.chunks, "dropped": self.dropped}
        (self.directory / "episode.json").write_text(json.dumps(meta, indent=2))
