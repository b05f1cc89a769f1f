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
from edge.preprocess import DEPTH_VALID_WEIGHT, FrameSpec, lanczos_taps


class LanczosAxis(nn.Module):
    """Lanczos-3 downscale of a channels-last image [N, H, W, C] by an integer factor along H
    (`axis=1`, `other_size` = the width it will see) or W (`axis=2`).

    A banded matrix product done in blocks: the axis is cut into blocks of `block · factor`
    pixels that give `block` output pixels each, and an output block sums the contributions
    of its own input block and `reach` neighbours on each side. All contributions come from
    ONE matmul of every input block with the stacked kernels; the shifted sum then runs on the
    small result. The full-resolution image is read once, with no transpose, pad or slice at
    full resolution: those memory-bound passes, not the arithmetic, were what cost time in
    onnxruntime (benchmarks/README.md). Zero blocks at the ends plus a per-pixel
    renormalization give Pillow's border handling.
    """

    def __init__(self, size: int, factor: int, channels: int, axis: int, other_size: int = 1, block: int = 4):
        super().__init__()
        taps, left = lanczos_taps(factor)
        out_size = size // factor
        block_in = block * factor
        self.blocks = -(-out_size // block)
        self.reach = -(-max(left, len(taps) - left) // block_in)
        self.pad_end = self.blocks * block_in - size  # only when the size is not a block multiple
        neighbours = 2 * self.reach + 1
        # kernel[k, p, j]: weight of pixel p of input block b + k − reach for output j of block b
        kernel = np.zeros((neighbours, block_in, block))
        for j in range(block):
            for q in range(neighbours * block_in):  # q counts from the start of block b − reach
                t = q - self.reach * block_in - (factor * j - left)
                if 0 <= t < len(taps):
                    kernel[q // block_in, q % block_in, j] = taps[t]
        # Contribution of input block b to output block b + reach − k, as neighbour k.
        eye = np.eye(channels)
        if axis == 2:  # [.., bi·C] @ [bi·C, K·block·C], channels kept apart
            stacked = np.einsum("kpj,cd->pckjd", kernel, eye).reshape(block_in * channels, -1)
        else:  # [K·block, bi] @ [.., bi, W·C]
            stacked = kernel.transpose(0, 2, 1).reshape(neighbours * block, block_in)
        padded = np.zeros(self.reach * block_in + size + self.pad_end + self.reach * block_in)
        padded[self.reach * block_in : self.reach * block_in + size] = 1.0
        start = self.reach * block_in - left
        covered = np.array(
            [padded[start + factor * i : start + factor * i + len(taps)] @ taps for i in range(out_size)]
        )
        # Full trailing shape, so that onnxruntime takes its fast broadcast path (a [out, 1]
        # factor against [1, H, out, C] was 10× slower than the matmul itself).
        if axis == 2:
            renormalize = np.repeat((1 / covered)[:, None], channels, axis=1)
        else:
            renormalize = np.broadcast_to((1 / covered)[:, None, None], (out_size, other_size, channels))
        self.register_buffer("stacked", torch.tensor(stacked, dtype=torch.float32))
        self.register_buffer(
            "renormalize", torch.tensor(np.ascontiguousarray(renormalize), dtype=torch.float32)
        )
        self.axis, self.block, self.block_in, self.out_size = axis, block, block_in, out_size
        self.neighbours = neighbours

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, h, w, c = x.shape
        blocks, neighbours, reach = self.blocks, self.neighbours, self.reach
        if self.axis == 2:
            if self.pad_end:
                x = F.pad(x, (0, 0, 0, self.pad_end))
            parts = (x.reshape(n, h, blocks, self.block_in * c) @ self.stacked).reshape(
                n, h, blocks, neighbours, self.block * c
            )
            parts = F.pad(parts, (0, 0, 0, 0, reach, reach))
            out = sum(parts[:, :, k : k + blocks, k] for k in range(neighbours))
            out = out.reshape(n, h, blocks * self.block, c)[:, :, : self.out_size]
        else:
            if self.pad_end:
                x = F.pad(x, (0, 0, 0, 0, 0, self.pad_end))
            parts = (self.stacked @ x.reshape(n, blocks, self.block_in, w * c)).reshape(
                n, blocks, neighbours, self.block, w * c
            )
            parts = F.pad(parts, (0, 0, 0, 0, 0, 0, reach, reach))
            out = sum(parts[:, k : k + blocks, k] for k in range(neighbours))
            out = out.reshape(n, blocks * self.block, w, c)[:, : self.out_size]
        return out * self.renormalize


class Preprocess(nn.Module):
    """rgb uint8 [1, H, W, 3], depth [1, H, W] in camera units →
    (rgb levels [1, 3, h, w] in 0…255, depth [1, 1, h, w] in camera units), both float."""

    def __init__(self, spec: FrameSpec, with_depth: bool):
        super().__init__()
        height, width, factor = spec.raw_height, spec.raw_width, spec.downscale
        self.identity = factor == 1
        self.rgb_width = LanczosAxis(width, factor, 3, axis=2)
        self.rgb_height = LanczosAxis(height, factor, 3, axis=1, other_size=spec.model_width)
        self.with_depth = with_depth
        if with_depth:
            self.depth_width = LanczosAxis(width, factor, 2, axis=2)
            self.depth_height = LanczosAxis(height, factor, 2, axis=1, other_size=spec.model_width)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None):
        image = rgb.to(torch.float32)  # channels-last as the camera gives it
        if not self.identity:
            # Like Pillow: horizontal pass back to 8 bits, then vertical.
            image = torch.clamp(torch.round(self.rgb_width(image)), 0, 255)
            image = torch.clamp(torch.round(self.rgb_height(image)), 0, 255)
        image = image.permute(0, 3, 1, 2)  # at model resolution: cheap
        if not self.with_depth:
            return image, None
        depth = depth.to(torch.float32)
        # A normalized convolution over valid pixels: filter validity and depth together.
        # Depth is 0 exactly where it is invalid, so depth · validity is depth itself.
        stacked = torch.stack((torch.clamp(depth, max=1.0), depth), dim=-1)
        if not self.identity:
            stacked = self.depth_height(self.depth_width(stacked))
        weight, total = stacked[..., 0].unsqueeze(1), stacked[..., 1].unsqueeze(1)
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
