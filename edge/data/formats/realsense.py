"""RealSense recordings (`.bag` from realsense-viewer, `.db3` from librealsense ≥ 2.57), played
by librealsense with depth aligned to color; the labels come from a steering log (CSV
`timestamp_ms,steering_rad` or `timestamp_ms,servo`, on the camera's clock)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from edge.data.recording import Frame, Recording, SourceDataError, labelled_chunks, read_steering_log
from runtime.config import SteeringSettings
from runtime.errors import SourceEnded, SourceError
from runtime.realsense import RecordingSource


def realsense_frames(path: Path) -> Iterator[Frame]:
    """Every frameset of the recording, in order."""
    try:
        with RecordingSource(path) as source:
            while True:
                try:
                    frameset = source.read(1.0)
                except SourceEnded:
                    return
                yield frameset.rgb, frameset.depth, frameset.frame_number, frameset.timestamp_ms
    except SourceError as error:
        raise SourceDataError(str(error)) from None


def realsense_recording(
    path: Path, steering_log: Path, steering: SteeringSettings | None = None
) -> Recording:
    """A RealSense .bag/.db3 + its steering log."""
    command_ms, command_rad = read_steering_log(steering_log, steering or SteeringSettings())
    try:
        with RecordingSource(path) as source:
            info = source.info
    except SourceError as error:
        raise SourceDataError(str(error)) from None
    meta = {
        "source": f"RealSense recording {path.name}",
        "width": info.width,
        "height": info.height,
        "fps": info.fps,
        "depth_units_m": info.depth_units_m,
        "depth_aligned_to_color": True,
        "intrinsics": info.intrinsics.to_dict() if info.intrinsics else None,
        "driver": "human",
    }
    notes: list[str] = []
    return Recording(
        str(path),
        meta,
        lambda: labelled_chunks(realsense_frames(path), command_ms, command_rad, meta, notes),
        notes,
    )
