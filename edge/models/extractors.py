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
from edge.models.zacn import zacn_offsets, zacn_offsets_authors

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


def authors_pads(
    layers: tuple[tuple[int, int, int], ...], input_hw: tuple[int, int], doubled: int
) -> list[tuple[int, int, int, int]]:
    """(left, right, top, bottom) per layer as the authors' padded DCN/ZACN code pads: before
    each stride-2 layer a TF-"same" pad computed for the nominal size (the input halved once
    per stride-2 layer before it, not the size that arrives), and from layer `doubled` on the
    convolution's own padding of 1 on every side as well (the RGB path: every layer, so layers
    1-3 are padded twice; their DCN offset net: from the third)."""
    pads, (height, width), halvings = [], input_hw, 0
    for index, (_, kernel, stride) in enumerate(layers):
        top = bottom = left = right = 0
        if stride > 1:
            top, bottom = same_padding(height // 2**halvings, kernel, stride)
            left, right = same_padding(width // 2**halvings, kernel, stride)
            halvings += 1
        extra = 1 if index >= doubled else 0
        pads.append((left + extra, right + extra, top + extra, bottom + extra))
    return pads


class ConvStack(nn.Module):
    """Conv + ReLU layers, unpadded, TF-"same" padded for a fixed input size, or padded as
    `pads` says ((left, right, top, bottom) per layer, `authors_pads`)."""

    def __init__(
        self,
        in_channels: int,
        layers: tuple[tuple[int, int, int], ...],
        input_hw: tuple[int, int],
        padded: bool,
        relu_last: bool = True,
        pads: list[tuple[int, int, int, int]] | None = None,
    ):
        super().__init__()
        modules: list[nn.Module] = []
        height, width = input_hw
        channels = in_channels
        for index, (filters, kernel, stride) in enumerate(layers):
            if pads is not None:
                left, right, top, bottom = pads[index]
                modules.append(nn.ZeroPad2d((left, right, top, bottom)))
                height = (height + top + bottom - kernel) // stride + 1
                width = (width + left + right - kernel) // stride + 1
            else:
                if padded:
                    top, bottom = same_padding(height, kernel, stride)
                    left, right = same_padding(width, kernel, stride)
                    modules.append(nn.ZeroPad2d((left, right, top, bottom)))
                height = conv_output_size(height, kernel, stride, padded)
                width = conv_output_size(width, kernel, stride, padded)
            modules.append(nn.Conv2d(channels, filters, kernel, stride))
            if relu_last or index < len(layers) - 1:
                modules.append(nn.ReLU())
            if height < 1 or width < 1:
                raise ValueError(f"input {input_hw} is too small for the convolution stack")
            channels = filters
        self.layers = nn.Sequential(*modules)
        self.output_shape = (channels, height, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Channels-last memory (the same numbers, another layout): oneDNN's convolutions, forward
        # and backward, run faster on it than on NCHW (a training epoch on 2 cores is mostly
        # these; an EARLY-LSTM batch: 2.4× on an AVX-512 EPYC, 1.56× with oneDNN held to AVX2).
        # Left out of an export's trace, where layout is onnxruntime's.
        if not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()):
            x = x.contiguous(memory_format=torch.channels_last)
        return self.layers(x)


def receptive_field_centres(
    layers: tuple[tuple[int, int, int], ...], input_hw: tuple[int, int], padded: bool
) -> tuple[tuple[float, float], int]:
    """Where the output cells of a conv stack are centred in its input: cell (i, j) at input
    pixel (top + stride·i, left + stride·j); returns ((top, left), stride)."""
    offsets, stride = [0.0, 0.0], 1
    sizes = list(input_hw)
    for _, kernel, layer_stride in layers:
        for axis in (0, 1):
            before = same_padding(sizes[axis], kernel, layer_stride)[0] if padded else 0
            offsets[axis] += stride * ((kernel - 1) / 2 - before)
            sizes[axis] = conv_output_size(sizes[axis], kernel, layer_stride, padded)
        stride *= layer_stride
    return (offsets[0], offsets[1]), stride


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
        self.normalize = PerImageNormalization(config.normalization, config.zscore_unbiased)
        self.head = ConvHead(config.in_channels, (config.input_height, config.input_width), config.padded)
        self.features = FEATURES

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.head(self.normalize(frames))


class LateFusion(nn.Module):
    """LATE: one head on RGB, one on depth, features concatenated (64)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        input_hw = (config.input_height, config.input_width)
        self.normalize = PerImageNormalization(config.normalization, config.zscore_unbiased)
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
        self.normalize = PerImageNormalization(config.normalization, config.zscore_unbiased)
        authors = config.padded and config.authors_padding  # their doubled padding: a 12×24 map
        rgb_pads = authors_pads(HEAD_LAYERS[:5], input_hw, doubled=0) if authors else None
        self.rgb_convs = ConvStack(3, HEAD_LAYERS[:5], input_hw, config.padded, pads=rgb_pads)
        channels, height, width = self.rgb_convs.output_shape
        self.map_hw = (height, width)
        self.deform = DeformConv2d(channels, 8, kernel_size=3, stride=1, padding=1)
        self.fc = nn.Linear(8 * height * width, FEATURES)
        self.features = FEATURES
        self.kind = config.extractor
        if self.kind == "dcn":
            offset_pads = authors_pads(DCN_OFFSET_LAYERS, input_hw, doubled=2) if authors else None
            self.offset_net = ConvStack(
                1,
                DCN_OFFSET_LAYERS,
                input_hw,
                config.padded,
                relu_last=config.dcn_offset_relu,
                pads=offset_pads,
            )
            if self.offset_net.output_shape[1:] != self.map_hw:
                raise ValueError("DCN offset map does not match the feature map")
        else:
            self.zacn = config.zacn_offsets
            self.map_intrinsics: Intrinsics = config.intrinsics.scaled(width, height)
            if self.zacn == "aligned":
                self._align(config, HEAD_LAYERS[:5])

    def _align(self, config: ModelConfig, layers) -> None:
        """Depth for the map where each cell's receptive field is centred: the mean over the
        stride × stride box around that centre (outside the frame: no data), and the intrinsics
        of that sampling."""
        (top, left), stride = receptive_field_centres(
            layers, (config.input_height, config.input_width), config.padded
        )
        # Cell 0's box: `stride` whole pixels around its centre (half a pixel off for even strides).
        half = (stride - 1) / 2  # from a box's first pixel to its centre
        self.box = (round(top - half), round(left - half), stride)
        box_top, box_left, _ = self.box
        camera = config.intrinsics.scaled(config.input_width, config.input_height)
        height, width = self.map_hw
        self.map_intrinsics = Intrinsics(
            width, height, camera.fx / stride, camera.fy / stride,
            (camera.cx - box_left - half) / stride, (camera.cy - box_top - half) / stride,
        )  # fmt: skip

    def _aligned_depth(self, depth: torch.Tensor) -> torch.Tensor:
        top, left, stride = self.box
        height, width = self.map_hw
        rows, cols = depth.shape[2], depth.shape[3]
        bottom, right = top + stride * height, left + stride * width
        pad = (max(0, -left), max(0, right - cols), max(0, -top), max(0, bottom - rows))
        depth = F.pad(depth, pad)[:, :, top + pad[2] : bottom + pad[2], left + pad[0] : right + pad[0]]
        return F.avg_pool2d(depth, stride)

    def offsets(self, frames: torch.Tensor, normalized: torch.Tensor) -> torch.Tensor:
        """Deformable-conv offsets [N, 18, h, w] from the depth channel."""
        if self.kind == "dcn":
            return self.offset_net(normalized[:, 3:])
        if self.zacn == "authors":  # their code: the model's (normalized) input, corners aligned
            depth = F.interpolate(normalized[:, 3:], size=self.map_hw, mode="bilinear", align_corners=True)
            return zacn_offsets_authors(depth)
        # ZACN works on metric depth, so it takes the channel before normalization.
        if self.zacn == "aligned":
            return zacn_offsets(self._aligned_depth(frames[:, 3:]), self.map_intrinsics)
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
