"""Per-image normalization, a layer of the model so that it is exported with it."""

from __future__ import annotations

import torch
from torch import nn


def _minmax(x: torch.Tensor) -> torch.Tensor:
    flat = x.flatten(1)
    low = flat.amin(dim=1).view(-1, 1, 1, 1)
    high = flat.amax(dim=1).view(-1, 1, 1, 1)
    # A constant image (a blank depth frame) maps to zeros instead of dividing by zero.
    return (x - low) / (high - low).clamp_min(1e-12)


def _zscore(x: torch.Tensor, unbiased: bool = False) -> torch.Tensor:
    # tf.image.per_image_standardization: population std, floored at 1/sqrt(numel); `unbiased`:
    # the authors' code (torch's default std), with the same floor.
    flat = x.flatten(1)
    mean = flat.mean(dim=1).view(-1, 1, 1, 1)
    std = flat.std(dim=1, unbiased=unbiased).view(-1, 1, 1, 1)
    return (x - mean) / std.clamp_min(flat.shape[1] ** -0.5)


def _zscore_unbiased(x: torch.Tensor) -> torch.Tensor:
    return _zscore(x, unbiased=True)


_MODES = {
    "none": (),
    "minmax": (_minmax,),
    "zscore": (_zscore,),
    "both": (_minmax, _zscore),
}


class PerImageNormalization(nn.Module):
    """Normalizes each image of a batch [N, C, H, W] on its own.

    The RGB channels (0–2) are normalized jointly, the depth channel (3, when present)
    separately, with `mode` one of none, minmax, zscore, both (minmax, then zscore);
    `zscore_unbiased`: the z-score divides by the unbiased std (the authors' code).
    """

    def __init__(self, mode: str = "none", zscore_unbiased: bool = False):
        super().__init__()
        if mode not in _MODES:
            raise ValueError(f"normalization: unknown {mode!r}; choose one of {', '.join(_MODES)}")
        self.mode = mode
        zscore = _zscore_unbiased if zscore_unbiased else _zscore
        self._steps = tuple(zscore if step is _zscore else step for step in _MODES[mode])

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if not self._steps:
            return frames
        parts = [frames[:, :3], frames[:, 3:]] if frames.shape[1] > 3 else [frames]
        normalized = []
        for part in parts:
            for step in self._steps:
                part = step(part)
            normalized.append(part)
        return torch.cat(normalized, dim=1) if len(normalized) > 1 else normalized[0]

    def extra_repr(self) -> str:
        return f"mode={self.mode}"
