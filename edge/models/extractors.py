"""The five feature extractors: RGB, EARLY, LATE (the convolutional head) and DCN, ZACN.

Each takes frames [N, C, H, W] (RGB in [0, 1], then depth in metres) and returns features
[N, F]; `features` gives F.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from edge.camera import Intrinsics
from edge.models.config import ModelConfig
from edge.models.deform import DeformConv2d
from edge.models.normalization import PerImageNormalization
from edge.models.zacn import zacn_offsets

# (filters, kernel, stride) of the six layers of the convolutional head (DESIGN §2).
HEAD_LAYERS = ((24, 5, 2), (36, 5, 2), (48, 3, 2), (64, 5, 1), (64, 5, 1), (8, 3, 1))
# The DCN offset network on the depth channel; its last layer gives the 18 offset channels.
DCN_OFFSET_LAYERS = ((24, 5, 2), (36, 5, 2), (48, 3, 2), (64, 5, 1), (18, 5, 1))
FEATURES = 32


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TF-style "same" padding (before, after) for one dimension; the extra pixel goes after."""
    if stride == 1:
        return kernel // 2, kernel // 2
    remainder = size % stride
    total = max(kernel - stride, 0) if remainder == 0 else max(kernel - remainder, 0)
    return total // 2, total - total // 2


def conv_output_size(size: int, kernel: int, stride: int, padded: bool) -> int:
    if padded:
        return -(-size // stride) if stride > 1 else size
    return (size - kernel) // stride + 1


class ConvStack(nn.Module):
    """Conv + ReLU layers, unpadded or TF-"same" padded for a fixed input size."""

    def __init__(
        self,
        in_channels: int,
        layers: tuple[tuple[int, int, int], ...],
        input_hw: tuple[int, int],
        padded: bool,
        relu_last: bool = True,
    ):
        super().__init__()
        modules: list[nn.Module] = []
        height, width = input_hw
        channels = in_channels
        for index, (filters, kernel, stride) in enumerate(layers):
            if padded:
                top, bottom = same_padding(height, kernel, stride)
                left, right = same_padding(width, kernel, stride)
                modules.append(nn.ZeroPad2d((left, right, top, bottom)))
            modules.append(nn.Conv2d(channels, filters, kernel, stride))
            if relu_last or index < len(layers) - 1:
                modules.append(nn.ReLU())
            height = conv_output_size(height, kernel, stride, padded)
            width = conv_output_size(width, kernel, stride, padded)
            if height < 1 or width < 1:
                raise ValueError(f"input {input_hw} is too small for the convolution stack")
            channels = filters
        self.layers = nn.Sequential(*modules)
        self.output_shape = (channels, height, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class ConvHead(nn.Module):
    """The six-layer head, Flatten, Linear(·, 32), ReLU."""

    def __init__(self, in_channels: int, input_hw: tuple[int, int], padded: bool):
        super().__init__()
        self.convs = ConvStack(in_channels, HEAD_LAYERS, input_hw, padded)
        channels, height, width = self.convs.output_shape
        self.fc = nn.Linear(channels * height * width, FEATURES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.fc(self.convs(x).flatten(1)))


class SingleHead(nn.Module):
    """RGB (3 channels) and EARLY (4 channels, RGB + depth stacked): one head."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.normalize = PerImageNormalization(config.normalization)
        self.head = ConvHead(config.in_channels, (config.input_height, config.input_width), config.padded)
        self.features = FEATURES

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.head(self.normalize(frames))


class LateFusion(nn.Module):
    """LATE: one head on RGB, one on depth, features concatenated (64)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        input_hw = (config.input_height, config.input_width)
        self.normalize = PerImageNormalization(config.normalization)
        self.rgb_head = ConvHead(3, input_hw, config.padded)
        self.depth_head = ConvHead(1, input_hw, config.padded)
        self.features = 2 * FEATURES

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        frames = self.normalize(frames)
        return torch.cat((self.rgb_head(frames[:, :3]), self.depth_head(frames[:, 3:])), dim=1)


class DepthAdapted(nn.Module):
    """DCN and ZACN: layers 1–5 of the head on RGB, then a deformable 3×3 conv (64→8) whose
    offsets come from depth: learned by a small CNN (DCN) or from geometry (ZACN)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        input_hw = (config.input_height, config.input_width)
        self.normalize = PerImageNormalization(config.normalization)
        self.rgb_convs = ConvStack(3, HEAD_LAYERS[:5], input_hw, config.padded)
        channels, height, width = self.rgb_convs.output_shape
        self.map_hw = (height, width)
        self.deform = DeformConv2d(channels, 8, kernel_size=3, stride=1, padding=1)
        self.fc = nn.Linear(8 * height * width, FEATURES)
        self.features = FEATURES
        self.kind = config.extractor
        if self.kind == "dcn":
            self.offset_net = ConvStack(
                1, DCN_OFFSET_LAYERS, input_hw, config.padded, relu_last=config.dcn_offset_relu
            )
            if self.offset_net.output_shape[1:] != self.map_hw:
                raise ValueError("DCN offset map does not match the feature map")
        else:
            self.map_intrinsics: Intrinsics = config.intrinsics.scaled(width, height)

    def offsets(self, frames: torch.Tensor, normalized: torch.Tensor) -> torch.Tensor:
        """Deformable-conv offsets [N, 18, h, w] from the depth channel."""
        if self.kind == "dcn":
            return self.offset_net(normalized[:, 3:])
        # ZACN works on metric depth, so it takes the channel before normalization.
        depth = F.interpolate(frames[:, 3:], size=self.map_hw, mode="bilinear", align_corners=False)
        return zacn_offsets(depth, self.map_intrinsics)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        normalized = self.normalize(frames)
        features = self.rgb_convs(normalized[:, :3])
        features = F.relu(self.deform(features, self.offsets(frames, normalized)))
        return F.relu(self.fc(features.flatten(1)))


def build_extractor(config: ModelConfig) -> nn.Module:
    if config.extractor in ("rgb", "early"):
        return SingleHead(config)
    if config.extractor == "late":
        return LateFusion(config)
    return DepthAdapted(config)
