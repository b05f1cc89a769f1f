"""Noise robustness of attention: SSIM between attention maps of clean and noisy frames.

The noise is the paper's: Gaussian with variance 0.1, 0.2, 0.3 added to the RGB input in
[0, 1] units (clipped to [0, 1]), the same perturbation as the simulator's `noise_variance`.
SSIM is scikit-image's (`structural_similarity`, data range 1).
"""

from __future__ import annotations

import numpy as np
import torch
from skimage.metrics import structural_similarity

from edge.analysis.visualbackprop import visual_backprop
from edge.models.policy import Policy

PAPER_VARIANCES = (0.1, 0.2, 0.3)


def ssim(first: np.ndarray, second: np.ndarray) -> float:
    """SSIM of two maps in [0, 1]."""
    return float(structural_similarity(first, second, data_range=1.0))


def add_rgb_noise(frames: torch.Tensor, variance: float, generator: torch.Generator) -> torch.Tensor:
    noisy = frames.clone()
    noise = torch.randn(noisy[:, :3].shape, generator=generator) * variance**0.5
    noisy[:, :3] = (noisy[:, :3] + noise).clamp(0.0, 1.0)
    return noisy


def attention_ssim(
    model: Policy, frames: torch.Tensor, variances=PAPER_VARIANCES, seed: int = 0, batch: int = 16
) -> dict[float, dict[str, list[float]]]:
    """For each variance and each attention map of the model: the SSIM of every frame's
    noisy map against its clean map. frames: [N, C, H, W] in model units."""
    generator = torch.Generator().manual_seed(seed)
    result: dict[float, dict[str, list[float]]] = {}
    for variance in variances:
        scores: dict[str, list[float]] = {}
        for start in range(0, len(frames), batch):
            part = frames[start : start + batch]
            clean = visual_backprop(model, part)
            noisy = visual_backprop(model, add_rgb_noise(part, variance, generator))
            for key in clean:
                scores.setdefault(key, []).extend(
                    ssim(a.numpy(), b.numpy()) for a, b in zip(clean[key], noisy[key], strict=True)
                )
        result[variance] = scores
    return result
