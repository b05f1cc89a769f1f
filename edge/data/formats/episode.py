"""Episode directories (`edge-run --record`, teleop, `python -m edge.sim generate`): the labels
are the commands recorded with each frame."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from edge.data.recording import Frame, Recording, SourceDataError
from edge.episodes import EpisodeError, iter_chunks, read_episode_meta

KEYS = ("rgb", "depth", "steering_rad", "duty", "frame_number", "timestamp_ms")


def episode_recording(directory: Path) -> Recording:
    try:
        meta = read_episode_meta(directory)
    except EpisodeError as error:
        raise SourceDataError(str(error)) from None

    def chunks() -> Iterator[dict[str, np.ndarray]]:
        try:
            for chunk in iter_chunks(directory):
                yield {key: chunk[key] for key in KEYS if key in chunk}
        except EpisodeError as error:
            raise SourceDataError(str(error)) from None

    return Recording(str(directory), dict(meta), chunks)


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
