"""Noise robustness of attention: SSIM between attention maps of clean and noisy frames.

The noise is the paper's: Gaussian with variance 0.1, 0.2, 0.3 at the model's input, on RGB and
depth by default, from the one definition the closed loop also uses (`edge.input_noise`: the
simulator's `noise_variance`). SSIM is scikit-image's (`structural_similarity`, data range 1).
"""

from __future__ import annotations

import numpy as np
import torch
from skimage.metrics import structural_similarity

from edge.analysis.visualbackprop import visual_backprop
from edge.input_noise import PAPER_VARIANCES, InputNoise
from edge.models.policy import Policy


def ssim(first: np.ndarray, second: np.ndarray) -> float:
    """SSIM of two maps in [0, 1]."""
    return float(structural_similarity(first, second, data_range=1.0))


def add_noise(frames: torch.Tensor, noise: InputNoise) -> torch.Tensor:
    """frames [N, C, h, w] in model units, with `noise` (edge.input_noise's graph)."""
    return torch.from_numpy(noise.apply(frames.numpy()))


def attention_ssim(
    model: Policy,
    frames: torch.Tensor,
    variances=PAPER_VARIANCES,
    seed: int = 0,
    batch: int = 16,
    channels: str = "rgbd",
    clip: bool = True,
) -> dict[float, dict[str, list[float]]]:
    """For each variance and each attention map of the model: the SSIM of every frame's
    noisy map against its clean map. frames: [N, C, H, W] in model units."""
    result: dict[float, dict[str, list[float]]] = {}
    for variance in variances:
        scores: dict[str, list[float]] = {}
        for start in range(0, len(frames), batch):
            part = frames[start : start + batch]
            noise = InputNoise(variance, channels, clip, seed=seed * 10_000 + start)
            clean = visual_backprop(model, part)
            noisy = visual_backprop(model, add_noise(part, noise))
            for key in clean:
                scores.setdefault(key, []).extend(
                    ssim(a.numpy(), b.numpy()) for a, b in zip(clean[key], noisy[key], strict=True)
                )
        result[variance] = scores
    return result
