"""`python -m edge.data build`: episodes (from `edge-run --record` or the simulator) →
compressed `.npz` shards of downscaled frames with steering labels, and a manifest.

The downscale is `edge.preprocess` (the same coefficients the exported graph runs). Each shard
holds one recording's consecutive frames: `rgb` uint8 [n, h, w, 3], `depth` uint16 [n, h, w]
(when recorded), `steering_rad` float32 [n] (the command sent at that frame: the model's, the
human's or the expert's), `frame_number`, `timestamp_ms`. `manifest.json` lists recordings
(source, driver, track, frames, intrinsics) and shards (file, recording, frames, SHA-256).
Shards are written atomically and the manifest after each recording, so an interrupted build
keeps what it finished.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from edge.episodes import EpisodeError, iter_chunks, read_episode_meta
from edge.preprocess import FrameSpec, downscale_depth, downscale_rgb

SHARD_FRAMES = 256
FORMAT = "edge-dataset"
FORMAT_VERSION = 1


class DatasetError(Exception):
    pass


@dataclass
class BuildReport:
    recordings: int
    frames: int
    shards: int


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_shard(path: Path, arrays: dict[str, np.ndarray]) -> None:
    partial = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(partial, **arrays)
    partial.replace(path)


def _flush(out: Path, manifest: dict, pending: dict[str, list], recording: int) -> None:
    """Writes the pending frames of one recording as the next shard."""
    if not pending["rgb"]:
        return
    name = f"shard-{len(manifest['shards']):05d}.npz"
    arrays = {key: np.concatenate(values) for key, values in pending.items() if values}
    _write_shard(out / name, arrays)
    manifest["shards"].append(
        {"file": name, "recording": recording, "frames": len(arrays["rgb"]), "sha256": _sha256(out / name)}
    )
    for values in pending.values():
        values.clear()


def build_dataset(episodes: list[Path], out: Path, downscale: int = 4) -> BuildReport:
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "recordings": [], "shards": []}
    frames_total = 0
    for recording_index, episode in enumerate(tqdm(episodes, desc="recordings", unit="rec")):
        try:
            meta = read_episode_meta(episode)
        except EpisodeError as error:
            raise DatasetError(str(error)) from None
        spec = FrameSpec(
            meta["width"], meta["height"], downscale, meta["depth_units_m"], meta["depth_aligned_to_color"]
        )
        pending: dict[str, list] = {
            key: [] for key in ("rgb", "depth", "steering_rad", "frame_number", "timestamp_ms")
        }
        shards_before = len(manifest["shards"])
        frames = 0

        try:
            for chunk in iter_chunks(episode):
                pending["rgb"].append(np.stack([downscale_rgb(frame, downscale) for frame in chunk["rgb"]]))
                if "depth" in chunk:
                    pending["depth"].append(
                        np.stack([downscale_depth(frame, downscale) for frame in chunk["depth"]])
                    )
                for key in ("steering_rad", "frame_number", "timestamp_ms"):
                    pending[key].append(chunk[key])
                frames += len(chunk["rgb"])
                if sum(len(part) for part in pending["rgb"]) >= SHARD_FRAMES:
                    _flush(out, manifest, pending, recording_index)
        except EpisodeError as error:
            raise DatasetError(f"{error} (recording {episode}); shards written so far are kept") from None
        _flush(out, manifest, pending, recording_index)
        manifest["recordings"].append(
            {
                "index": recording_index,
                "source": str(episode),
                "driver": meta.get("driver"),
                "track": meta.get("track"),
                "frames": frames,
                "shards": list(range(shards_before, len(manifest["shards"]))),
                "frame_spec": spec.to_dict(),
                "intrinsics": meta.get("intrinsics"),
            }
        )
        frames_total += frames
        manifest_path.write_text(json.dumps(manifest, indent=2))
    return BuildReport(len(manifest["recordings"]), frames_total, len(manifest["shards"]))
