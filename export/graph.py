"""The exported step as a torch module: raw camera frames and state in, steering and state out.

Preprocessing runs the coefficients of `edge.preprocess` as strided depthwise convolutions, so
the graph computes what the dataset builder computed for training (a test holds them together).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from edge.models import Policy
from edge.preprocess import DEPTH_VALID_WEIGHT, FrameSpec, lanczos_taps, lanczos_weights


class LanczosWidth(nn.Module):
    """Lanczos-3 downscale of [N, C, H, W] along W by an integer factor.

    A banded matrix product done in blocks: W is cut into blocks of `block · factor` pixels
    that give `block` output pixels each; an output block reads its own input block and
    `reach` neighbours on each side, so the product is a few dense [.., bi] @ [bi, block]
    matmuls instead of a 1×24 strided depthwise convolution (which onnxruntime runs ~4×
    slower). Zero padding plus a per-column renormalization gives Pillow's border handling.
    """

    def __init__(self, size: int, factor: int, block: int = 4):
        super().__init__()
        taps, left = lanczos_taps(factor)
        out_size = size // factor
        block_in = block * factor
        self.blocks = -(-out_size // block)
        self.reach = -(-max(left, len(taps) - left) // block_in)
        self.pad_right = self.blocks * block_in - size + self.reach * block_in
        self.pad_left = self.reach * block_in
        neighbours = 2 * self.reach + 1
        kernel = np.zeros((neighbours, block_in, block))
        for j in range(block):
            for q in range(neighbours * block_in):  # q counts from the start of block b − reach
                t = q - self.reach * block_in - (factor * j - left)
                if 0 <= t < len(taps):
                    kernel[q // block_in, q % block_in, j] = taps[t]
        padded = np.zeros(self.pad_left + size + self.pad_right)
        padded[self.pad_left : self.pad_left + size] = 1.0
        start = self.pad_left - left
        covered = np.array(
            [padded[start + factor * i : start + factor * i + len(taps)] @ taps for i in range(out_size)]
        )
        self.register_buffer("kernel", torch.tensor(kernel, dtype=torch.float32))
        self.register_buffer("renormalize", torch.tensor(1 / covered, dtype=torch.float32))
        self.block, self.block_in, self.out_size = block, block_in, out_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, _ = x.shape
        x = F.pad(x, (self.pad_left, self.pad_right)).reshape(n, c, h, -1, self.block_in)
        out = sum(x[:, :, :, k : k + self.blocks] @ self.kernel[k] for k in range(self.kernel.shape[0]))
        out = out.reshape(n, c, h, self.blocks * self.block)[..., : self.out_size]
        return out * self.renormalize


class LanczosHeight(nn.Module):
    """Lanczos-3 downscale of [N, C, H, W] along H: Pillow's exact matrix, one matmul."""

    def __init__(self, size: int, factor: int):
        super().__init__()
        weights = lanczos_weights(size, size // factor)
        self.register_buffer("weights", torch.tensor(weights, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.matmul(self.weights, x)


class Preprocess(nn.Module):
    """rgb uint8 [1, H, W, 3], depth [1, H, W] in camera units →
    (rgb levels [1, 3, h, w] in 0…255, depth [1, 1, h, w] in camera units), both float."""

    def __init__(self, spec: FrameSpec, with_depth: bool):
        super().__init__()
        self.identity = spec.downscale == 1
        self.width = LanczosWidth(spec.raw_width, spec.downscale)
        self.height = LanczosHeight(spec.raw_height, spec.downscale)
        self.with_depth = with_depth

    def downscale(self, x: torch.Tensor, to_uint8: bool) -> torch.Tensor:
        if self.identity:
            return x
        # Like Pillow: horizontal pass (back to 8 bits for RGB), then vertical.
        x = self.width(x)
        if to_uint8:
            x = torch.clamp(torch.round(x), 0, 255)
        return self.height(x)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None):
        # Transpose while still uint8: 4× less memory to move than after the cast.
        image = rgb.permute(0, 3, 1, 2).to(torch.float32)
        image = torch.clamp(torch.round(self.downscale(image, to_uint8=True)), 0, 255)
        if not self.with_depth:
            return image, None
        depth = depth.to(torch.float32).unsqueeze(1)
        valid = (depth > 0).to(torch.float32)
        # Validity and depth·validity filtered together: a normalized convolution.
        filtered = self.downscale(torch.cat((valid, depth * valid), dim=1), to_uint8=False)
        weight, total = filtered[:, :1], filtered[:, 1:]
        usable = weight >= DEPTH_VALID_WEIGHT
        depth = torch.where(usable, total / torch.where(usable, weight, torch.ones_like(weight)), 0.0)
        return image, torch.clamp(torch.round(depth), 0, 65535)


class StepGraph(nn.Module):
    """One policy step on raw frames: `forward(rgb, [depth,] *state) -> (steering, *state)`.

    rgb: uint8 [1, H, W, 3]; depth: integer [1, H, W] in camera units (the ONNX file declares it
    uint16); state: float32 [1, n] per state tensor; steering: float32 [1], radians.
    """

    def __init__(self, model: Policy, spec: FrameSpec):
        super().__init__()
        config = model.config
        if (spec.model_height, spec.model_width) != (config.input_height, config.input_width):
            raise ValueError(
                f"frames of {spec.raw_width}x{spec.raw_height} downscaled by {spec.downscale} "
                f"give {spec.model_width}x{spec.model_height}, but {config.architecture} takes "
                f"{config.input_width}x{config.input_height}"
            )
        self.model = model
        self.uses_depth = config.uses_depth
        self.depth_units_m = spec.depth_units_m
        self.preprocess = Preprocess(spec, config.uses_depth)

    def frame(self, rgb: torch.Tensor, depth: torch.Tensor | None) -> torch.Tensor:
        """The model input [1, C, h, w]: RGB/255, then depth in metres."""
        image, depth = self.preprocess(rgb, depth)
        image = image / 255.0
        if depth is None:
            return image
        return torch.cat((image, depth * self.depth_units_m), dim=1)

    def forward(self, *inputs: torch.Tensor):
        if self.uses_depth:
            rgb, depth, *state = inputs
        else:
            (rgb, *state), depth = inputs, None
        steering, next_state = self.model.step(self.frame(rgb, depth), tuple(state))
        return (steering, *next_state)
