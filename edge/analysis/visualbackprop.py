"""VisualBackProp (Bojarski et al. 2016): which input pixels the convolutions respond to.

For each convolution layer, average its post-ReLU feature maps over channels. Start at the
deepest average; carry it back through each layer with that layer's kernel and stride but all
weights 1 (the transpose of a ones-kernel convolution, so padding and deformable sampling
positions are honoured exactly), multiply by the next shallower average, and repeat down to
the input; normalize each mask to [0, 1].

The transpose is taken with autograd: a ones-kernel convolution is linear in its input, so
its transpose applied to a mask is the gradient of ⟨op(x), mask⟩ with respect to x. For the
deformable layer of DCN/ZACN the op is the same deformable convolution with the offsets the
model computed for this frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from edge.models.deform import deform_conv2d
from edge.models.extractors import ConvStack, DepthAdapted, LateFusion, SingleHead
from edge.models.policy import Policy


@dataclass
class Stage:
    """One convolution layer: the channel mean of its post-ReLU output [N, h, w], the size
    of its input map, and its ones-kernel op (1-channel input map → 1-channel output map)."""

    average: torch.Tensor
    input_hw: tuple[int, int]
    ones_op: Callable[[torch.Tensor], torch.Tensor]


def trace_stack(stack: ConvStack, x: torch.Tensor) -> tuple[torch.Tensor, list[Stage]]:
    """Runs a ConvStack on `x`, recording one Stage per convolution."""
    stages: list[Stage] = []
    pad: nn.ZeroPad2d | None = None
    conv: nn.Conv2d | None = None
    input_hw = tuple(x.shape[-2:])
    modules = list(stack.layers)
    for index, module in enumerate(modules):
        if isinstance(module, nn.ZeroPad2d):
            pad, input_hw = module, tuple(x.shape[-2:])
        elif isinstance(module, nn.Conv2d):
            if pad is None:
                input_hw = tuple(x.shape[-2:])
            conv = module
        x = module(x)
        last_of_conv = conv is not None and (
            index + 1 == len(modules) or isinstance(modules[index + 1], nn.ZeroPad2d | nn.Conv2d)
        )
        if last_of_conv:  # after the ReLU (or after a last conv without one)
            stages.append(Stage(x.mean(dim=1), input_hw, _conv_ones_op(conv, pad)))
            pad = conv = None
    return x, stages


def _conv_ones_op(conv: nn.Conv2d, pad: nn.ZeroPad2d | None) -> Callable[[torch.Tensor], torch.Tensor]:
    ones = torch.ones(1, 1, *conv.kernel_size)

    def op(x: torch.Tensor) -> torch.Tensor:
        if pad is not None:
            x = pad(x)
        return F.conv2d(x, ones.to(x), stride=conv.stride, padding=conv.padding, dilation=conv.dilation)

    return op


def backprop_mask(stages: list[Stage]) -> torch.Tensor:
    """The VisualBackProp mask [N, H, W] at the first stage's input, each in [0, 1]."""
    mask = stages[-1].average
    for position in range(len(stages) - 1, -1, -1):
        stage = stages[position]
        probe = torch.zeros(mask.shape[0], 1, *stage.input_hw, requires_grad=True)
        with torch.enable_grad():
            (mask,) = torch.autograd.grad(stage.ones_op(probe), probe, grad_outputs=mask[:, None])
        mask = mask[:, 0]
        if position > 0:
            mask = mask * stages[position - 1].average
    flat = mask.flatten(1)
    low, high = flat.min(dim=1, keepdim=True).values, flat.max(dim=1, keepdim=True).values
    return ((flat - low) / (high - low).clamp_min(1e-12)).view_as(mask)


def visual_backprop(model: Policy, frames: torch.Tensor) -> dict[str, torch.Tensor]:
    """Attention masks [N, H, W] in [0, 1] for frames [N, C, H, W] (model units).

    RGB/EARLY: `{"frame"}`; LATE: `{"rgb", "depth"}` (one per stream); DCN/ZACN: `{"rgb"}`,
    through the RGB convolutions and the deformable layer (its offsets from depth).
    """
    extractor = model.extractor
    with torch.no_grad():
        if isinstance(extractor, SingleHead):
            _, stages = trace_stack(extractor.head.convs, extractor.normalize(frames))
            return {"frame": backprop_mask(stages)}
        if isinstance(extractor, LateFusion):
            normalized = extractor.normalize(frames)
            _, rgb_stages = trace_stack(extractor.rgb_head.convs, normalized[:, :3])
            _, depth_stages = trace_stack(extractor.depth_head.convs, normalized[:, 3:])
            return {"rgb": backprop_mask(rgb_stages), "depth": backprop_mask(depth_stages)}
        if isinstance(extractor, DepthAdapted):
            normalized = extractor.normalize(frames)
            features, stages = trace_stack(extractor.rgb_convs, normalized[:, :3])
            offsets = extractor.offsets(frames, normalized)
            deform = extractor.deform
            output = F.relu(deform(features, offsets))
            ones = torch.ones(1, 1, *deform.weight.shape[-2:])

            def deform_op(x: torch.Tensor) -> torch.Tensor:
                return deform_conv2d(x, offsets, ones, None, deform.stride, deform.padding, deform.dilation)

            stages.append(Stage(output.mean(dim=1), tuple(features.shape[-2:]), deform_op))
            return {"rgb": backprop_mask(stages)}
    raise TypeError(f"no VisualBackProp for extractor {type(extractor).__name__}")
