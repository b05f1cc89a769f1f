"""The exported step as a torch module: raw camera frames and state in, steering and state out.

Preprocessing runs the weight matrices of `edge.preprocess` (Pillow's Lanczos-3), so the graph
computes what the dataset builder computed for training (a test holds them together). How it
runs them was chosen by measuring onnxruntime on 2 cores (README, Benchmarks): passes over
the full-resolution frame cost more than the arithmetic, and slices, pads and transposes along
the inner (width) axis cost most of all. So each pass reads the frame once, in large pieces:

- the horizontal RGB pass takes the camera's uint8 pixels as they are (no float copy of the
  frame): column windows, each one integer matmul (`MatMulInteger`, uint8 × int8, exact) with
  the window's weights split into two int8 parts (hi + lo/128: 15 bits, error < 0.02 levels);
- vertical passes gather overlapping row windows (contiguous rows) and run one batched matmul;
- depth, linear in both passes, goes vertical first, so its horizontal pass is on 1/factor of
  the rows.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from edge.models import Policy
from edge.preprocess import DEPTH_VALID_WEIGHT, FrameSpec, lanczos_weights


def lanczos_windows(size: int, factor: int, group: int) -> list[tuple[int, int, np.ndarray]]:
    """Output pixels in groups of `group`: (first, end, weights [group', end − first]) with the
    input window each group reads; Pillow's border renormalization is in the weights."""
    weights = lanczos_weights(size, size // factor)
    windows = []
    for first_out in range(0, size // factor, group):
        rows = weights[first_out : first_out + group]
        used = np.flatnonzero(rows.any(axis=0))
        first, end = int(used[0]), int(used[-1]) + 1
        windows.append((first, end, rows[:, first:end]))
    return windows


class LanczosRows(nn.Module):
    """The vertical pass of [H, R] (R = width × channels) → float [H/factor, R].

    Groups of `group` output rows read overlapping windows of the same height (shifted inside
    the image at the borders): one Gather of contiguous rows, one batched MatMul.
    """

    def __init__(self, size: int, factor: int, group: int = 20):
        super().__init__()
        windows = lanczos_windows(size, factor, group)
        span = max(end - first for first, end, _ in windows)
        index, matrices = [], np.zeros((len(windows), group, span))
        for g, (first, end, weights) in enumerate(windows):
            start = min(first, size - span)
            matrices[g, : len(weights), first - start : end - start] = weights
            index.append(np.arange(start, start + span))
        self.register_buffer("index", torch.tensor(np.concatenate(index)))
        self.register_buffer("matrices", torch.tensor(matrices, dtype=torch.float32))
        self.out_size, self.span = size // factor, span

    def windows(self, x: torch.Tensor) -> torch.Tensor:
        return x[self.index].reshape(len(self.matrices), self.span, -1)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """`windows`: `self.windows(x)` as float (a caller may filter it first)."""
        return (self.matrices @ windows).reshape(-1, windows.shape[-1])[: self.out_size]


class LanczosColumns(nn.Module):
    """The horizontal pass of float [R, W] → [R, W/factor]: per column window one Slice and one
    MatMul with the window's weights, then one Concat."""

    def __init__(self, size: int, factor: int, group: int = 16):
        super().__init__()
        self.bounds = []
        for g, (first, end, weights) in enumerate(lanczos_windows(size, factor, group)):
            self.register_buffer(f"matrix{g}", torch.tensor(weights.T, dtype=torch.float32))
            self.bounds.append((first, end))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [x[:, a:b] @ getattr(self, f"matrix{g}") for g, (a, b) in enumerate(self.bounds)]
        return torch.cat(parts, dim=1)


class _MatMulInteger(torch.autograd.Function):
    """uint8 [R, K] × int8 [K, N] → exact int32, exported as one ONNX `MatMulInteger`. In torch
    it runs in float32, which is exact here: every |sum| stays far below 2²⁴."""

    @staticmethod
    def forward(ctx, x, weights):  # noqa: ARG004
        return (x.to(torch.float32) @ weights.to(torch.float32)).to(torch.int32)

    @staticmethod
    def symbolic(g, x, weights):
        return g.op("MatMulInteger", x, weights)


class _QuantizeLinear(torch.autograd.Function):
    """float → uint8 as round(x / scale), half to even, saturated at 0 and 255: one ONNX
    `QuantizeLinear`, 2-3× faster in onnxruntime than Round + Clip."""

    @staticmethod
    def forward(ctx, x, scale: float):  # noqa: ARG004
        return torch.clamp(torch.round(x / scale), 0, 255).to(torch.uint8)

    @staticmethod
    def symbolic(g, x, scale: float):
        scale = g.op("Constant", value_t=torch.tensor(scale, dtype=torch.float32))
        zero = g.op("Constant", value_t=torch.tensor(0, dtype=torch.uint8))
        return g.op("QuantizeLinear", x, scale, zero)


def to_uint8(x: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """round(x / scale) clipped to 0…255, as uint8."""
    return _QuantizeLinear.apply(x, scale)


class LanczosColumnsUint8(nn.Module):
    """The horizontal pass of channels-last uint8 [R, W·C] → uint8 [R, W/factor·C], rounded and
    saturated like Pillow's 8-bit intermediate.

    All window weights ⊗ I_C share one scale (the largest weight becomes 127) and are split
    into int8 `hi` and `lo` = round(128 · rest); per window x·hi · 128 + x·lo, exact in int32,
    then one rounding by scale / 128.
    """

    def __init__(self, size: int, factor: int, channels: int, group: int = 16):
        super().__init__()
        windows = lanczos_windows(size, factor, group)
        matrices = [np.kron(weights.T, np.eye(channels)) for _, _, weights in windows]
        scale = max(np.abs(matrix).max() for matrix in matrices) / 127
        self.bounds = [(first * channels, end * channels) for first, end, _ in windows]
        for g, matrix in enumerate(matrices):
            hi = np.round(matrix / scale)
            lo = np.round((matrix / scale - hi) * 128)
            self.register_buffer(f"hi{g}", torch.tensor(hi, dtype=torch.int8))
            self.register_buffer(f"lo{g}", torch.tensor(lo, dtype=torch.int8))
        self.step = float(128 / scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = []
        for g, (a, b) in enumerate(self.bounds):
            window = x[:, a:b]
            hi = _MatMulInteger.apply(window, getattr(self, f"hi{g}"))
            parts.append(hi * 128 + _MatMulInteger.apply(window, getattr(self, f"lo{g}")))
        return to_uint8(torch.cat(parts, dim=1).to(torch.float32), self.step)


class Preprocess(nn.Module):
    """rgb uint8 [1, H, W, 3], depth [1, H, W] in camera units →
    (rgb levels [1, 3, h, w] in 0…255, depth [1, 1, h, w] in camera units), both float."""

    def __init__(self, spec: FrameSpec, with_depth: bool):
        super().__init__()
        height, width, factor = spec.raw_height, spec.raw_width, spec.downscale
        self.raw = (height, width)
        self.small = (spec.model_height, spec.model_width)
        self.identity = factor == 1
        self.with_depth = with_depth
        if self.identity:
            return
        self.rgb_width = LanczosColumnsUint8(width, factor, 3)
        self.rgb_height = LanczosRows(height, factor)
        if with_depth:
            self.depth_height = LanczosRows(height, factor)
            self.depth_width = LanczosColumns(width, factor)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None):
        (height, width), (h, w) = self.raw, self.small
        if self.identity:
            image = rgb.to(torch.float32)
        else:
            # Like Pillow: the horizontal pass back to 8 bits, then the vertical.
            image = self.rgb_width(rgb.reshape(height, width * 3))
            image = self.rgb_height(self.rgb_height.windows(image).to(torch.float32))
            image = to_uint8(image).to(torch.float32)
        image = image.reshape(1, h, w, 3).permute(0, 3, 1, 2)  # at model resolution: cheap
        if not self.with_depth:
            return image, None
        # A normalized convolution over valid pixels: filter validity and depth together.
        # Depth is 0 exactly where it is invalid, so depth · validity is depth itself.
        depth = depth.to(torch.float32).reshape(height, width)
        if self.identity:
            weight, total = torch.clamp(depth, max=1.0), depth
        else:
            windows = self.depth_height.windows(depth)
            both = torch.cat(
                (self.depth_height(torch.clamp(windows, max=1.0)), self.depth_height(windows)), dim=0
            )
            weight, total = self.depth_width(both).reshape(2, h, w)
        usable = weight >= DEPTH_VALID_WEIGHT
        depth = torch.where(usable, total / torch.where(usable, weight, torch.ones_like(weight)), 0.0)
        return image, torch.clamp(torch.round(depth), 0, 65535).reshape(1, 1, h, w)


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
