"""What every recording becomes, whatever its format: a `Recording`, whose chunks are
consecutive frames with their steering labels; and how labels and laps are found for formats
that carry the steering as a separate stream (RealSense recordings with a log, ROS bags).

Labels for logs and bags: the steering stream is interpolated linearly at each frame's
timestamp; frames before the first or after the last command have no label and are left out.
Lap intervals: an episode's `laps_ms`, or a sidecar `RECORDING.laps.csv` (`start_s,end_s` per
lap, seconds from the first frame); without either, the whole recording is one lap.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.errors import EdgeError
from runtime.config import SteeringSettings

CHUNK_FRAMES = 64
# (rgb uint8 [H, W, 3], depth uint16 [H, W] or None, frame number, timestamp in ms)
Frame = tuple[np.ndarray, np.ndarray | None, int, float]


class SourceDataError(EdgeError):
    """A recording cannot be read as training data; the message names it and the problem."""


@dataclass(frozen=True)
class Recording:
    """One drive: `meta` (width, height, depth_units_m, depth_aligned_to_color, intrinsics,
    driver, track, direction, laps_ms or laps_s) and `chunks()`, which yields dicts of `rgb`
    uint8 [n, H, W, 3], `depth` uint16 [n, H, W] (optional), `steering_rad` float32,
    `frame_number` int64 and `timestamp_ms` float64, in time order. Reading the chunks may add
    to `notes` (frames left out and why) and set `meta["first_frame_ms"]`."""

    source: str
    meta: dict
    chunks: Callable[[], Iterator[dict[str, np.ndarray]]]
    notes: list[str] = field(default_factory=list)


def label_frames(
    frame_ms: np.ndarray, command_ms: np.ndarray, command_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Steering at each frame timestamp, linearly interpolated in the command stream; and
    which frames lie inside the stream (the others have no label)."""
    order = np.argsort(command_ms, kind="stable")
    command_ms, command_rad = np.asarray(command_ms)[order], np.asarray(command_rad)[order]
    labels = np.interp(frame_ms, command_ms, command_rad).astype(np.float32)
    inside = (frame_ms >= command_ms[0]) & (frame_ms <= command_ms[-1])
    return labels, inside


def labelled_chunks(
    frames: Iterator[Frame], command_ms: np.ndarray, command_rad: np.ndarray, meta: dict, notes: list[str]
) -> Iterator[dict[str, np.ndarray]]:
    """Frames grouped into labelled chunks of CHUNK_FRAMES; unlabelled frames are left out and
    counted in `notes`. Sets `meta["first_frame_ms"]` (lap times count from it)."""
    pending: list[Frame] = []
    unlabelled = 0

    def flush() -> tuple[dict[str, np.ndarray], int]:
        timestamps = np.array([item[3] for item in pending], np.float64)
        labels, inside = label_frames(timestamps, command_ms, command_rad)
        chunk = {
            "rgb": np.stack([item[0] for item in pending])[inside],
            "steering_rad": labels[inside],
            "frame_number": np.array([item[2] for item in pending], np.int64)[inside],
            "timestamp_ms": timestamps[inside],
        }
        if pending[0][1] is not None:
            chunk["depth"] = np.stack([item[1] for item in pending])[inside]
        pending.clear()
        return chunk, int((~inside).sum())

    for item in frames:
        meta.setdefault("first_frame_ms", item[3])
        pending.append(item)
        if len(pending) < CHUNK_FRAMES:
            continue
        chunk, missing = flush()
        unlabelled += missing
        if len(chunk["rgb"]):
            yield chunk
    if pending:
        chunk, missing = flush()
        unlabelled += missing
        if len(chunk["rgb"]):
            yield chunk
    if unlabelled:
        notes.append(f"{unlabelled} frames outside the steering stream have no label and were left out")


def read_steering_log(path: Path, steering: SteeringSettings) -> tuple[np.ndarray, np.ndarray]:
    """CSV with a header: `timestamp_ms` and `steering_rad` (or `servo`, mapped back)."""
    if not path.is_file():
        raise SourceDataError(f"{path}: no such steering log")
    try:
        with path.open() as file:
            rows = list(csv.DictReader(file))
        times = np.array([float(row["timestamp_ms"]) for row in rows])
        if rows and "steering_rad" in rows[0]:
            angles = np.array([float(row["steering_rad"]) for row in rows])
        else:
            angles = np.array([steering.angle_for(float(row["servo"])) for row in rows])
    except (KeyError, ValueError, TypeError) as error:
        raise SourceDataError(
            f"{path}: a steering log is CSV with a header and columns timestamp_ms and steering_rad "
            f"(or servo): {error}"
        ) from None
    if len(times) < 2:
        raise SourceDataError(f"{path}: fewer than two steering commands")
    return times, angles


def read_laps_csv(path: Path) -> list[list[float]]:
    """`start_s,end_s` rows (seconds from the recording's first frame) → [[start_s, end_s], …]."""
    laps = []
    try:
        with path.open() as file:
            for number, row in enumerate(csv.reader(file), start=1):
                if not row or row[0].strip().startswith("#") or row[0].strip() == "start_s":
                    continue
                start, end = float(row[0]), float(row[1])
                if end <= start:
                    raise ValueError(f"line {number}: the lap ends before it starts")
                laps.append([start, end])
    except (ValueError, IndexError) as error:
        raise SourceDataError(f"{path}: not a laps file (start_s,end_s per line): {error}") from None
    return laps


def with_laps(recording: Recording, path: Path) -> Recording:
    """Lap intervals (`meta["laps_s"]`, seconds from the first frame) from the sidecar
    `PATH.laps.csv` when there is one."""
    sidecar = path.with_name(path.name + ".laps.csv")
    if sidecar.is_file():
        recording.meta["laps_s"] = read_laps_csv(sidecar)
    return recording
