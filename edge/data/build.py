"""`edge-data build`: recordings (edge.data.formats: episodes, RealSense recordings with a
steering log, ROS bags) → compressed `.npz` shards of downscaled frames with steering labels,
and a manifest.

The downscale is `edge.preprocess_graph.Downscaler`: the very graph the exported models run in
front of the network, under onnxruntime, so shards hold what the car's model sees. Each shard
holds one recording's consecutive frames: `rgb` uint8 [n, h, w, 3], `depth` uint16 [n, h, w]
(when recorded), `steering_rad` float32 [n] (the command sent at that frame: the model's, the
human's or the expert's), `frame_number`, `timestamp_ms`, `lap`. Only frames inside the
recording's lap intervals are kept, and a shard never spans two laps. `manifest.json` lists
recordings (source, driver, track, direction, frames per lap, intrinsics, notes such as
unlabelled frames) and shards (file, recording, frames, SHA-256).
Shards are written atomically and the manifest after each recording, so an interrupted build
keeps what it finished; its `complete` is false until the last recording is in (a manifest
without it comes from before the flag and was complete).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from edge.camera import Intrinsics, depth_to_color
from edge.data.recording import Recording, SourceDataError
from edge.episodes import DRIVER_PERSON
from edge.errors import EdgeError
from edge.preprocess import DATASET_FILTER, FrameSpec
from edge.preprocess_graph import Downscaler

SHARD_FRAMES = 256
FORMAT = "edge-dataset"
FORMAT_VERSION = 1
SHARD_KEYS = ("rgb", "depth", "steering_rad", "frame_number", "timestamp_ms", "lap", "driver", "weight")


class DatasetError(EdgeError):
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


def _write_manifest(path: Path, manifest: dict) -> None:
    """Whole or not at all: an interrupted write leaves the previous manifest."""
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps(manifest, indent=2))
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


def _within(timestamps_ms: np.ndarray, intervals: list) -> np.ndarray:
    """Which frames lie in any of the [start, end] intervals (frame timestamps, ms)."""
    inside = np.zeros(len(timestamps_ms), bool)
    for start, end in intervals:
        inside |= (timestamps_ms >= start) & (timestamps_ms <= end)
    return inside


def _weights(chunk: dict, meta: dict, correction_weight: float) -> np.ndarray:
    """What each frame's label weighs in the loss: where the episode says who drove, a frame
    the model drove on the car teaches nothing (its label is the model's own command: 0), one a
    person took over weighs `correction_weight` (HG-DAgger); where the simulator's expert labels
    every frame, every frame counts (1) and its takeovers weigh `correction_weight`; a person's
    whole drive, or a recording that does not say, weighs 1 everywhere."""
    ones = np.ones(len(chunk["steering_rad"]), np.float32)
    if "driver" not in chunk:
        return ones
    person = chunk["driver"] == DRIVER_PERSON
    if meta.get("labels") == "expert":
        return np.where(person, correction_weight, 1.0).astype(np.float32)
    if meta.get("driver") == "model":
        return np.where(person, correction_weight, 0.0).astype(np.float32)
    return ones


def _unflush(out: Path, manifest: dict, first: int) -> None:
    """Takes back the shards from `first` on (a recording left out after all)."""
    for shard in manifest["shards"][first:]:
        (out / shard["file"]).unlink(missing_ok=True)
    del manifest["shards"][first:]


def _lap_of(timestamps_ms: np.ndarray, laps_ms: list[list[float]] | None) -> np.ndarray:
    """Index of the lap interval [start, end) holding each frame, -1 outside every lap."""
    lap = np.full(len(timestamps_ms), -1 if laps_ms is not None else 0, np.int16)
    for index, (start, end) in enumerate(laps_ms or []):
        lap[(timestamps_ms >= start) & (timestamps_ms < end)] = index
    return lap


def _laps_ms(meta: dict, first_frame_ms: float) -> list[list[float]] | None:
    if "laps_ms" in meta:
        return meta["laps_ms"]
    if "laps_s" in meta:
        first = meta.get("first_frame_ms", first_frame_ms)
        return [[first + 1000 * start, first + 1000 * end] for start, end in meta["laps_s"]]
    return None


def _frame_spec(
    meta: dict, downscale: int, filter: str, align_at: str
) -> tuple[FrameSpec, np.ndarray | None]:
    """A recording's frame spec and, where depth is aligned at model resolution, the map of
    the camera that recorded it (from its episode.json)."""
    aligned = meta["depth_aligned_to_color"]
    if align_at == "camera" or not meta.get("has_depth", True):
        return FrameSpec(
            meta["width"], meta["height"], downscale, meta["depth_units_m"], aligned, filter
        ), None
    if aligned:
        raise DatasetError(
            "--depth-align-at model aligns the depth camera's own frames, but this recording's depth "
            "is aligned to color already; build it with --depth-align-at camera"
        )
    missing = [key for key in ("intrinsics", "depth_intrinsics", "depth_extrinsics") if not meta.get(key)]
    if missing:
        raise DatasetError(
            f"--depth-align-at model needs the camera's calibration, and this recording has no "
            f"{', '.join(missing)}; record it with edge-run (episode.json keeps it where depth is unaligned)"
        )
    spec = FrameSpec(meta["width"], meta["height"], downscale, meta["depth_units_m"], True, filter, "model")
    color, depth = Intrinsics.from_dict(meta["intrinsics"]), Intrinsics.from_dict(meta["depth_intrinsics"])
    extrinsics = meta["depth_extrinsics"]
    calibration = depth_to_color(
        depth, color, extrinsics["rotation"], extrinsics["translation_m"], spec.depth_units_m,
        (spec.model_width, spec.model_height),
    )  # fmt: skip
    return spec, calibration


def build_dataset(
    recordings: list[Recording],
    out: Path,
    downscale: int = 4,
    filter: str = DATASET_FILTER,
    align_at: str = "camera",
    correction_weight: float = 1.0,
    takeovers_only_s: float | None = None,
) -> BuildReport:
    """Writes every recording's frames inside its lap intervals as shards (each shard: one
    lap's consecutive frames) and the manifest; returns what was written. `filter` names the
    antialiasing filter (`edge.preprocess.FILTERS`); `align_at` "model" aligns unaligned depth
    at model resolution (`edge.preprocess.align_depth`, with each recording's calibration).

    Frames a person dropped as a bad take (`dropped_ms`) are left out. Where a recording says
    who drove, each frame's loss weight (`_weights`) goes into the shards with it, takeovers
    weighing `correction_weight`; with `takeovers_only_s`, a recording with takeovers keeps only
    each takeover and the `takeovers_only_s` seconds before it (the model's approach to its
    mistake, the context a recurrent model needs), and one whose frames all weigh 0 is left out."""
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "complete": False, "recordings": [],
                "shards": []}  # fmt: skip
    frames_total = 0
    for recording in tqdm(recordings, desc="recordings", unit="rec"):
        recording_index = len(manifest["recordings"])  # recordings left out take no index
        meta = recording.meta
        try:
            spec, calibration = _frame_spec(meta, downscale, filter, align_at)
        except (DatasetError, ValueError, KeyError, TypeError) as error:
            raise DatasetError(f"recording {recording.source}: {error}") from None
        downscaler = None
        pending: dict[str, list] = {key: [] for key in SHARD_KEYS}
        shards_before = len(manifest["shards"])
        frames_per_lap: dict[int, int] = {}
        duties: list[np.ndarray] = []  # the speed it was driven at, where the recording has it
        current_lap, weighed = None, 0.0
        try:
            for number, chunk in enumerate(recording.chunks()):
                if number == 0:  # lap times in seconds count from the first frame
                    laps_ms = _laps_ms(meta, float(chunk["timestamp_ms"][0]))
                lap = _lap_of(chunk["timestamp_ms"], laps_ms)
                lap[_within(chunk["timestamp_ms"], meta.get("dropped_ms", []))] = -1  # a bad take
                if takeovers_only_s is not None and meta.get("takeovers_ms"):
                    reach = [[start - 1000 * takeovers_only_s, end] for start, end in meta["takeovers_ms"]]
                    lap[~_within(chunk["timestamp_ms"], reach)] = -1
                weight = _weights(chunk, meta, correction_weight)
                for value in np.unique(lap[lap >= 0]):
                    keep = lap == value
                    if current_lap is not None and value != current_lap:
                        _flush(out, manifest, pending, recording_index)  # a shard never spans two laps
                    current_lap = int(value)
                    downscaler = downscaler or Downscaler(spec, with_depth="depth" in chunk)
                    rgbs = chunk["rgb"][keep]
                    depths = chunk["depth"][keep] if downscaler.with_depth else [None] * len(rgbs)
                    small = [
                        downscaler(rgb, depth, calibration) for rgb, depth in zip(rgbs, depths, strict=True)
                    ]
                    pending["rgb"].append(np.stack([rgb for rgb, _ in small]))
                    if downscaler.with_depth:
                        pending["depth"].append(np.stack([depth for _, depth in small]))
                    for key in ("steering_rad", "frame_number", "timestamp_ms"):
                        pending[key].append(chunk[key][keep])
                    pending["lap"].append(lap[keep])
                    if "driver" in chunk:
                        pending["driver"].append(chunk["driver"][keep])
                        pending["weight"].append(weight[keep])
                        if (weight[keep] != 1).any():  # the loader hands the weights to training
                            manifest["weighted"] = True
                    weighed += float(weight[keep].sum())
                    if "duty" in chunk:
                        duties.append(np.asarray(chunk["duty"])[keep])
                    frames_per_lap[current_lap] = frames_per_lap.get(current_lap, 0) + int(keep.sum())
                    if sum(len(part) for part in pending["rgb"]) >= SHARD_FRAMES:
                        _flush(out, manifest, pending, recording_index)
        except SourceDataError as error:
            raise DatasetError(
                f"{error} (recording {recording.source}); shards written so far are kept"
            ) from None
        _flush(out, manifest, pending, recording_index)
        frames = sum(frames_per_lap.values())
        if frames and not weighed:  # the model drove it all: nothing to learn from it
            _unflush(out, manifest, shards_before)
            continue
        manifest["recordings"].append(
            {
                "index": recording_index,
                "source": recording.source,
                "driver": meta.get("driver"),
                "track": meta.get("track"),
                "direction": meta.get("direction"),
                "frames": frames,
                "laps": [{"lap": lap, "frames": count} for lap, count in sorted(frames_per_lap.items())],
                "shards": list(range(shards_before, len(manifest["shards"]))),
                "frame_spec": spec.to_dict(),
                "intrinsics": meta.get("intrinsics"),
                "duty": round(float(np.median(np.concatenate(duties))), 4) if duties else None,
                # The steering range of the car that drove it (its servo calibration); None: not said.
                "steering_limits_rad": meta.get("steering_limits_rad"),
                "takeovers": len(meta.get("takeovers_ms", [])),
                "notes": recording.notes,
            }
        )
        frames_total += frames
        _write_manifest(manifest_path, manifest)
    manifest["complete"] = True
    _write_manifest(manifest_path, manifest)
    return BuildReport(len(manifest["recordings"]), frames_total, len(manifest["shards"]))


def same_drives(dataset: Path, like: Path, out: Path) -> BuildReport:
    """A dataset of `dataset`'s recordings that drove what `like`'s did (the same track and
    direction), in `like`'s order (so a split by recording splits both alike), its shards linked
    rather than copied: two ways of building one set of drives compared on the same drives
    (scripts/align-compare.sh)."""
    manifest = json.loads((dataset / "manifest.json").read_text())
    drives: dict[tuple, list[dict]] = {}
    for recording in manifest["recordings"]:
        drives.setdefault((recording.get("track"), recording.get("direction")), []).append(recording)
    out.mkdir(parents=True, exist_ok=True)
    recordings: list[dict] = []
    shards: list[dict] = []
    for wanted in json.loads((like / "manifest.json").read_text())["recordings"]:
        same = drives.get((wanted.get("track"), wanted.get("direction")))
        if not same:
            continue
        recording, numbers = same.pop(0), []
        for old in recording["shards"]:
            name = f"shard-{len(shards):05d}.npz"
            (out / name).unlink(missing_ok=True)
            (out / name).symlink_to((dataset / manifest["shards"][old]["file"]).resolve())
            numbers.append(len(shards))
            shards.append({**manifest["shards"][old], "file": name, "recording": len(recordings)})
        recordings.append({**recording, "index": len(recordings), "shards": numbers})
    if not recordings:
        raise DatasetError(f"{dataset}: none of its recordings drove what {like}'s did")
    (out / "manifest.json").write_text(
        json.dumps({**manifest, "recordings": recordings, "shards": shards}, indent=2)
    )
    return BuildReport(len(recordings), sum(r["frames"] for r in recordings), len(shards))


def aggregate(base: Path, more: list[Path], out: Path) -> BuildReport:
    """One dataset of `base`'s recordings and then those of `more` (DAgger's rounds), shards
    linked rather than copied and unpacked into `base`'s cache (content-addressed). The
    recordings of `more` train only (`"split": "train"`): the split of `base`'s recordings, its
    validation and test drives, stays what it was (`edge.data.loader.dataset_split`)."""
    manifests = [(path, json.loads((path / "manifest.json").read_text())) for path in [base, *more]]
    specs = {json.dumps(r["frame_spec"], sort_keys=True) for _, m in manifests for r in m["recordings"]}
    if len(specs) > 1:
        raise DatasetError(
            f"{', '.join(str(p) for p, _ in manifests)}: their frames differ ({' vs '.join(specs)})"
        )
    out.mkdir(parents=True, exist_ok=True)
    cache = out / ".cache"
    if not cache.exists():
        (base / ".cache").mkdir(exist_ok=True)
        cache.symlink_to((base / ".cache").resolve())
    recordings: list[dict] = []
    shards: list[dict] = []
    for number, (path, manifest) in enumerate(manifests):
        for recording in manifest["recordings"]:
            numbers = []
            for old in recording["shards"]:
                name = f"shard-{len(shards):05d}.npz"
                (out / name).unlink(missing_ok=True)
                (out / name).symlink_to((path / manifest["shards"][old]["file"]).resolve())
                numbers.append(len(shards))
                shards.append({**manifest["shards"][old], "file": name, "recording": len(recordings)})
            pinned = {"split": "train"} if number else {}
            recordings.append({**recording, "index": len(recordings), "shards": numbers, **pinned})
    aggregated = {**manifests[0][1], "recordings": recordings, "shards": shards, "complete": True,
                  "weighted": any(m.get("weighted") for _, m in manifests)}  # fmt: skip
    _write_manifest(out / "manifest.json", aggregated)
    return BuildReport(len(recordings), sum(r["frames"] for r in recordings), len(shards))
