"""16-frame training windows from a built dataset, split by recording (torch)."""

from __future__ import annotations

import json
import os
import threading
import warnings
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from edge.data.build import FORMAT, DatasetError


def read_manifest(root: str | Path) -> dict:
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{root}: no manifest.json; build the dataset first (python -m edge.data build)")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an {FORMAT} manifest")
    if not manifest.get("complete", True):
        warnings.warn(
            f"{root}: its build did not finish ({len(manifest['recordings'])} recordings in it); "
            "build it again for all of them",
            stacklevel=2,
        )
    return manifest


def split_recordings(count: int, seed: int, fractions=(0.6, 0.2, 0.2)) -> dict[str, list[int]]:
    """Shuffles the recordings with `seed` and cuts train/val/test (60/20/20 by default)."""
    order = np.random.default_rng(seed).permutation(count).tolist()
    train = round(fractions[0] * count)
    val = round(fractions[1] * count)
    if count >= 3:  # every split gets at least one recording
        train, val = min(max(train, 1), count - 2), max(val, 1)
    return {
        "train": sorted(order[:train]),
        "val": sorted(order[train : train + val]),
        "test": sorted(order[train + val :]),
    }


def dataset_split(manifest: dict, seed: int) -> dict[str, list[int]]:
    """A dataset's train/val/test recordings: `split_recordings` over those it leaves to the
    draw; those it pins (`"split"`, as DAgger's rounds are pinned to training) join their part."""
    free = [recording["index"] for recording in manifest["recordings"] if not recording.get("split")]
    split = {part: [free[i] for i in drawn] for part, drawn in split_recordings(len(free), seed).items()}
    for recording in manifest["recordings"]:
        if recording.get("split"):
            split[recording["split"]].append(recording["index"])
    return {part: sorted(indices) for part, indices in split.items()}


class SequenceDataset(torch.utils.data.Dataset):
    """Windows of `sequence` consecutive frames of one recording: `(frames [T, C, h, w],
    steering [T])`, RGB in [0, 1] then depth in metres (`with_depth`); of a dataset where some
    frame weighs other than 1 (`weighted`: takeovers, the model's own commands), `(frames,
    steering, weight [T])`, the loss weight of each frame's label (1 where a shard says nothing).

    Memory stays bounded for any dataset size: each compressed shard is unpacked once into
    uncompressed `.npy` files under `cache_dir` (default `DATASET/.cache`, keyed by the shard's
    SHA-256) and read memory-mapped, so only the pages in use are in RAM. `set_offset(k)`
    shifts every window by k frames (the trainer draws one per epoch, so every frame starts a
    window sometime without overlapping windows within an epoch).
    """

    def __init__(
        self,
        root,
        recordings: list[int],
        sequence: int = 16,
        stride: int | None = None,
        with_depth: bool = True,
        cache_dir: str | Path | None = None,
        open_shards: int = 64,
    ):
        self.root = Path(root)
        manifest = read_manifest(root)
        self.weighted = bool(manifest.get("weighted", False))
        self.sequence, self.stride, self.with_depth = sequence, stride or sequence, with_depth
        self.cache_dir = Path(cache_dir) if cache_dir else self.root / ".cache"
        self.open_shards = open_shards
        self.shards = manifest["shards"]
        self.depth_units = {}
        self.shard_indices: list[int] = []
        for recording in manifest["recordings"]:
            if recording["index"] in recordings:
                self.depth_units[recording["index"]] = recording["frame_spec"]["depth_units_m"]
                self.shard_indices.extend(recording["shards"])
        self._open: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self.set_offset(0)

    def set_offset(self, offset: int) -> None:
        self.windows: list[tuple[int, int]] = []  # (shard index, first frame)
        for shard_index in self.shard_indices:
            frames = self.shards[shard_index]["frames"]
            start = offset % self.stride if frames - offset % self.stride >= self.sequence else 0
            for first in range(start, frames - self.sequence + 1, self.stride):
                self.windows.append((shard_index, first))

    def __len__(self) -> int:
        return len(self.windows)

    def follows(self) -> list[bool]:
        """For each window, whether it begins where the window before it ends (the same
        recording, the next frames): a state carried from one into the next is the car's."""
        shard_start, end = [], {}  # a recording's shards hold its frames in order
        for shard in self.shards:
            shard_start.append(end.get(shard["recording"], 0))
            end[shard["recording"]] = shard_start[-1] + shard["frames"]
        starts = [(self.shards[s]["recording"], shard_start[s] + first) for s, first in self.windows]
        return [False] + [
            (recording, start) == (previous[0], previous[1] + self.sequence)
            for previous, (recording, start) in zip(starts, starts[1:], strict=False)
        ]

    def _unpack(self, index: int) -> None:
        """Shard → one uncompressed .npy per array in the cache (atomic per file; a partial file
        of its own per process, since runs of a sweep share the dataset and its cache)."""
        path = self.root / self.shards[index]["file"]
        try:
            with np.load(path) as data:
                arrays = {key: data[key] for key in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise DatasetError(f"{path}: corrupt shard ({error}); rebuild the dataset") from None
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        for key, array in arrays.items():
            target = self._cached(index, key)
            partial = target.with_name(f"{target.name}.{os.getpid()}-{threading.get_ident()}.partial.npy")
            np.save(partial, array)
            partial.replace(target)
        self._cached(index, "done").touch()

    def _cached(self, index: int, key: str) -> Path:
        return self.cache_dir / f"{self.shards[index]['sha256'][:20]}-{key}.npy"

    def _shard(self, index: int) -> dict[str, np.ndarray]:
        if index in self._open:
            self._open.move_to_end(index)
            return self._open[index]
        if not self._cached(index, "done").exists():
            self._unpack(index)
        keys = ["rgb", "steering_rad"] + (["depth"] if self.with_depth else [])
        keys += ["weight"] if self.weighted and self._cached(index, "weight").exists() else []
        arrays = {}
        for key in keys:
            path = self._cached(index, key)
            if not path.exists():
                if key == "depth":
                    raise DatasetError(
                        f"{self.root / self.shards[index]['file']}: no depth in this shard, "
                        "but the model needs depth"
                    )
                raise DatasetError(f"{path}: missing from the cache; delete {self.cache_dir} and retry")
            arrays[key] = np.load(path, mmap_mode="r")
        self._open[index] = arrays
        if len(self._open) > self.open_shards:
            self._open.popitem(last=False)
        return arrays

    def __getitem__(self, item: int) -> tuple[torch.Tensor, torch.Tensor]:
        shard_index, first = self.windows[item]
        arrays = self._shard(shard_index)
        window = slice(first, first + self.sequence)
        rgb = torch.from_numpy(np.array(arrays["rgb"][window])).permute(0, 3, 1, 2).float()
        channels = [rgb / 255.0]
        if self.with_depth:
            units = self.depth_units[self.shards[shard_index]["recording"]]
            depth = np.asarray(arrays["depth"][window], dtype=np.float32)
            channels.append(torch.from_numpy(depth)[:, None] * units)
        steering = np.array(arrays["steering_rad"][window], dtype=np.float32)
        if not self.weighted:
            return torch.cat(channels, dim=1), torch.from_numpy(steering)
        weight = (
            np.array(arrays["weight"][window], np.float32) if "weight" in arrays else np.ones_like(steering)
        )
        return torch.cat(channels, dim=1), torch.from_numpy(steering), torch.from_numpy(weight)
