"""Recorded episodes: raw framesets with the commands actually sent, torch-free.

`edge-run --record DIR` (and, later, the simulator) writes them; the dataset builder reads
them. An episode is a directory:
- `episode.json`: format, source, resolution, fps, depth units and alignment, intrinsics, who
  drove, frame and chunk counts;
- `chunk-00000.npz`, …: `rgb` uint8 [n, H, W, 3], `depth` uint16 [n, H, W] (when recorded),
  `frame_number` int64, `timestamp_ms` float64 (device clock), `steering_rad`, `servo`, `duty`,
  `erpm` float32 [n] (servo NaN where no command reached the VESC); and what the VESC last
  reported at each frame, `vesc_voltage_v`, `vesc_erpm`, `vesc_current_a` float32 [n] (NaN
  where it had not answered; not in episodes recorded before these fields existed); who drove
  each frame, `driver` uint8 [n] (DRIVER_MODEL, DRIVER_PERSON: a person took over, or drove),
  and what the model asked, `model_steering_rad` float32 [n] (NaN without a model).

`episode.json` also says what `steering_rad` is (`labels`: "sent", the command sent, as on the
car; "expert", the simulator's expert's label for the state, whatever was sent), where a person
took over (`takeovers_ms`: [start, end] in frame timestamps), what a person dropped as a bad take
(`dropped_ms`, the same), and the recording's own check of itself (`integrity`: ok, frames, the
fps reached against the camera's, frame-number gaps, frames lost to a slow disk, depth, problems).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from edge.errors import EdgeError

FORMAT = "edge-episode"
FORMAT_VERSION = 1
FIELDS = ("frame_number", "timestamp_ms", "steering_rad", "servo", "duty", "erpm")
VESC_FIELDS = ("vesc_voltage_v", "vesc_erpm", "vesc_current_a")
DRIVER_FIELDS = ("driver", "model_steering_rad")
DRIVER_MODEL, DRIVER_PERSON = 0, 1


class EpisodeError(EdgeError):
    pass


def read_episode_meta(directory: str | Path) -> dict:
    path = Path(directory) / "episode.json"
    if not path.is_file():
        raise EpisodeError(f"{directory}: no episode.json; not a recorded episode")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise EpisodeError(f"{path}: corrupt: {error}") from None
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise EpisodeError(f"{path}: not a version {FORMAT_VERSION} {FORMAT}")
    return meta


def iter_chunks(directory: str | Path) -> Iterator[dict[str, np.ndarray]]:
    """The episode's chunks in order, each a dict of arrays (see the module docstring)."""
    directory = Path(directory)
    read_episode_meta(directory)
    for path in sorted(directory.glob("chunk-*.npz")):
        try:
            with np.load(path) as data:
                yield {key: data[key] for key in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise EpisodeError(f"{path}: corrupt chunk: {error}") from None
