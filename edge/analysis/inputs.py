"""What the analyses read: a trained model with the frame spec it was trained on, and frames
at its resolution from a dataset, an episode or a RealSense recording (read by the formats of
`edge.data`, downscaled by `edge.preprocess_graph`)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import torch

from edge.errors import EdgeError
from edge.preprocess import FrameSpec, model_input
from edge.preprocess_graph import Downscaler


class AnalysisError(EdgeError):
    pass


def load_model(path: Path):
    """(the model in eval mode, the FrameSpec it was trained on) from a checkpoint."""
    from edge.models.checkpoint import CheckpointError, load_checkpoint

    try:
        checkpoint = load_checkpoint(path)
        return checkpoint.model.eval(), checkpoint.frame_spec
    except CheckpointError as error:
        raise AnalysisError(str(error)) from None


def _raw_frames(source: Path):
    """(rgb, depth) of every frame of an episode or a RealSense recording."""
    if (source / "episode.json").is_file():
        from edge.data.formats.episode import episode_frames

        frames = episode_frames(source)
    elif source.suffix in (".bag", ".db3"):
        from edge.data.formats.realsense import realsense_frames

        frames = realsense_frames(source)
    else:
        raise AnalysisError(f"{source}: not a dataset, an episode or a RealSense recording")
    return ((rgb, depth) for rgb, depth, _, _ in frames)


def _dataset_frames(source: Path, every: int):
    """(rgb, depth, depth units) of every `every`-th frame of each shard, already downscaled."""
    from edge.data.loader import read_manifest

    manifest = read_manifest(source)
    units = manifest["recordings"][0]["frame_spec"]["depth_units_m"]
    for shard in manifest["shards"]:
        with np.load(source / shard["file"]) as data:
            depth = data["depth"][::every] if "depth" in data else None
            for index, rgb in enumerate(data["rgb"][::every]):
                yield rgb, None if depth is None else depth[index], units


def load_frames(source: Path, spec: FrameSpec, count: int, every: int) -> tuple[np.ndarray, torch.Tensor]:
    """Up to `count` frames, every `every`-th, as (display RGB uint8 [N, h, w, 3], model input
    [N, C, h, w]) at the model's resolution."""
    if (source / "manifest.json").is_file():
        small = list(itertools.islice(_dataset_frames(source, every), count))
    else:
        small, downscaler = [], None
        for rgb, depth in itertools.islice(_raw_frames(source), 0, None, every):
            if rgb.shape[:2] != (spec.raw_height, spec.raw_width):
                raise AnalysisError(
                    f"{source}: frames are {rgb.shape[1]}×{rgb.shape[0]}, the model was trained on "
                    f"{spec.raw_width}×{spec.raw_height}"
                )
            downscaler = downscaler or Downscaler(spec, with_depth=depth is not None)
            small.append((*downscaler(rgb, depth), spec.depth_units_m))
            if len(small) == count:
                break
    if not small:
        raise AnalysisError(f"{source}: no frames")
    if small[0][0].shape[:2] != (spec.model_height, spec.model_width):
        raise AnalysisError(
            f"{source}: frames are {small[0][0].shape[1]}×{small[0][0].shape[0]}, the model takes "
            f"{spec.model_width}×{spec.model_height}"
        )
    inputs = [model_input(rgb, depth, units) for rgb, depth, units in small]
    return np.stack([rgb for rgb, _, _ in small]), torch.from_numpy(np.stack(inputs))
