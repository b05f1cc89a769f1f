"""16-frame training windows from a built dataset, split by recording (torch)."""

from __future__ import annotations

import json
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


class SequenceDataset(torch.utils.data.Dataset):
    """Windows of `sequence` consecutive frames of one recording: `(frames [T, C, h, w],
    steering [T])`, RGB in [0, 1] then depth in metres (`with_depth`). Shards are read on
    demand and a few kept (memory stays bounded for any dataset size)."""

    def __init__(
        self,
        root,
        recordings: list[int],
        sequence: int = 16,
        stride: int | None = None,
        with_depth: bool = True,
        cached_shards: int = 4,
    ):
        self.root = Path(root)
        manifest = read_manifest(root)
        self.sequence, self.with_depth, self.cached_shards = sequence, with_depth, cached_shards
        self.depth_units = {}
        self.windows: list[tuple[int, int]] = []  # (shard index, first frame)
        self.shards = manifest["shards"]
        for recording in manifest["recordings"]:
            if recording["index"] not in recordings:
                continue
            self.depth_units[recording["index"]] = recording["frame_spec"]["depth_units_m"]
            for shard_index in recording["shards"]:
                frames = self.shards[shard_index]["frames"]
                for first in range(0, frames - sequence + 1, stride or sequence):
                    self.windows.append((shard_index, first))
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()

    def __len__(self) -> int:
        return len(self.windows)

    def _shard(self, index: int) -> dict[str, np.ndarray]:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        path = self.root / self.shards[index]["file"]
        try:
            with np.load(path) as data:
                arrays = {key: data[key] for key in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise DatasetError(f"{path}: corrupt shard ({error}); rebuild the dataset") from None
        if self.with_depth and "depth" not in arrays:
            raise DatasetError(f"{path}: no depth in this shard, but the model needs depth")
        self._cache[index] = arrays
        if len(self._cache) > self.cached_shards:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, item: int) -> tuple[torch.Tensor, torch.Tensor]:
        shard_index, first = self.windows[item]
        arrays = self._shard(shard_index)
        window = slice(first, first + self.sequence)
        rgb = torch.from_numpy(arrays["rgb"][window]).permute(0, 3, 1, 2).float() / 255.0
        channels = [rgb]
        if self.with_depth:
            units = self.depth_units[self.shards[shard_index]["recording"]]
            channels.append(torch.from_numpy(arrays["depth"][window].astype(np.float32))[:, None] * units)
        return torch.cat(channels, dim=1), torch.from_numpy(arrays["steering_rad"][window].astype(np.float32))
