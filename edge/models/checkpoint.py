"""Checkpoint files: architecture config, training-time facts and weights in one file.

The file is written with `torch.save` and read with `torch.load(weights_only=True)`: it holds
only plain containers, strings, numbers and tensors, so loading never unpickles arbitrary
objects.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from edge.errors import EdgeError
from edge.models.config import ModelConfig, ModelConfigError
from edge.models.policy import Policy
from edge.preprocess import LEGACY_FILTER, FrameSpec

FORMAT = "edge-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(EdgeError):
    """A checkpoint cannot be used; the message names the file and the problem."""


@dataclass
class Checkpoint:
    model: Policy
    facts: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def frame_spec(self) -> FrameSpec:
        """The camera frames the model was trained on: the `frame_spec` fact, or (a checkpoint
        from before the fact) a D435i-style 4× Lanczos downscale to the model's input size."""
        config = self.model.config
        if "frame_spec" not in self.facts:
            return FrameSpec(
                raw_width=config.input_width * 4, raw_height=config.input_height * 4, downscale=4,
                filter=LEGACY_FILTER,
            )  # fmt: skip
        try:
            return FrameSpec.from_dict(self.facts["frame_spec"])
        except (TypeError, ValueError) as error:
            raise CheckpointError(f"{self.path}: facts: frame_spec: {error}") from None


def save_checkpoint(path: str | Path, model: Policy, facts: dict | None = None) -> Path:
    """Writes `model` and its training-time `facts` (JSON-able) to `path`, atomically."""
    path = Path(path)
    facts = dict(facts or {})
    json.dumps(facts)  # facts must stay plain data; fail here, not at load time
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(model.config.to_dict()),
        "facts": json.dumps(facts),
        "state_dict": {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()},
    }
    temporary = path.with_name(path.name + ".partial")
    torch.save(payload, temporary)
    temporary.replace(path)
    return path


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Checkpoint:
    """Reads a checkpoint; raises CheckpointError naming the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as error:
        raise CheckpointError(
            f"{path}: not a readable checkpoint (corrupt or truncated file?): {_first_line(error)}"
        ) from None
    except Exception as error:  # weights_only refuses pickled objects with UnpicklingError
        raise CheckpointError(f"{path}: refused to load: {_first_line(error)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an edge checkpoint (no '{FORMAT}' header)")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {payload.get('format_version')} is not supported "
            f"(this version reads {FORMAT_VERSION})"
        )
    try:
        config = ModelConfig.from_dict(json.loads(payload["config"]))
        facts = json.loads(payload["facts"])
        state_dict = payload["state_dict"]
    except (KeyError, TypeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: checkpoint is missing or has a malformed entry: {error}") from None
    except (ModelConfigError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid model config: {error}") from None
    model = Policy(config)
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"{path}: weights do not match architecture {config.architecture}: "
            f"{' '.join(str(error).split())[:400]}"
        ) from None
    model.eval()
    return Checkpoint(model=model, facts=facts, path=path)


def _first_line(error: Exception) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__
