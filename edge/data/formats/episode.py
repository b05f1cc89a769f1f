"""Episode directories (`edge-run --record`, teleop, `python -m edge.sim generate`, the
simulator's DAgger rounds): the labels are the commands recorded with each frame (or the
expert's, where the episode says `labels: expert`), with who drove each frame.

An episode that failed its own check when it was recorded (`integrity`) is refused with what
failed, and so is a chunk whose arrays do not hold one value per frame or frames of another
size than the episode says."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from edge.data.recording import Frame, Recording, SourceDataError
from edge.episodes import EpisodeError, iter_chunks, read_episode_meta

KEYS = ("rgb", "depth", "steering_rad", "duty", "frame_number", "timestamp_ms", "driver")


def episode_recording(directory: Path) -> Recording:
    try:
        meta = read_episode_meta(directory)
    except EpisodeError as error:
        raise SourceDataError(str(error)) from None
    check = meta.get("integrity") or {"ok": True}
    if not check.get("ok", True):
        problems = "; ".join(check.get("problems", []))
        raise SourceDataError(
            f"{directory}: failed its own check when it was recorded ({problems}); "
            "record it again or leave it out"
        )

    def chunks() -> Iterator[dict[str, np.ndarray]]:
        try:
            for path, chunk in zip(
                sorted(Path(directory).glob("chunk-*.npz")), iter_chunks(directory), strict=False
            ):
                _check_chunk(path, chunk, meta)
                yield {key: chunk[key] for key in KEYS if key in chunk}
        except EpisodeError as error:
            raise SourceDataError(str(error)) from None

    return Recording(str(directory), dict(meta), chunks)


def _check_chunk(path: Path, chunk: dict[str, np.ndarray], meta: dict) -> None:
    """One value per frame in every per-frame array; frames of the episode's size; depth as
    uint16 (the camera's units). Raises SourceDataError naming the chunk and what is wrong."""
    frames = len(chunk.get("rgb", ()))
    if chunk.get("rgb") is None or chunk["rgb"].shape[1:] != (meta["height"], meta["width"], 3):
        got = None if chunk.get("rgb") is None else chunk["rgb"].shape
        raise SourceDataError(f"{path}: corrupt: rgb {got} is not [n, {meta['height']}, {meta['width']}, 3]")
    if "depth" in chunk and (
        chunk["depth"].dtype != np.uint16 or chunk["depth"].shape != (frames, meta["height"], meta["width"])
    ):
        raise SourceDataError(
            f"{path}: corrupt: depth {chunk['depth'].dtype} {chunk['depth'].shape} is not uint16 like rgb"
        )
    for key in ("steering_rad", "frame_number", "timestamp_ms", "duty", "driver"):
        if key in chunk and len(chunk[key]) != frames:
            raise SourceDataError(f"{path}: corrupt: {len(chunk[key])} values of {key} for {frames} frames")
    if "steering_rad" not in chunk:
        raise SourceDataError(f"{path}: corrupt: no steering_rad (the labels)")


def episode_frames(directory: Path) -> Iterator[Frame]:
    """The episode's raw frames in order."""
    for chunk in episode_recording(directory).chunks():
        depth = chunk.get("depth")
        for row in range(len(chunk["rgb"])):
            yield (
                chunk["rgb"][row],
                None if depth is None else depth[row],
                int(chunk["frame_number"][row]),
                float(chunk["timestamp_ms"][row]),
            )
