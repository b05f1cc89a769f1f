"""The exported step as a torch module: frames at model resolution and state in, steering and
state out. The export puts `edge.preprocess_graph` (raw camera frames → these frames) in front
of it, so the file on the car takes the camera's frames.
"""

from __future__ import annotations

import torch
from torch import nn

from edge.models import Policy
from edge.preprocess import FrameSpec


class StepGraph(nn.Module):
    """One policy step: `forward(rgb_small, [depth_small,] *state) -> (steering, *state)`.

    rgb_small: uint8 [1, 3, h, w]; depth_small: integer [1, h, w] in camera units (the ONNX file
    declares it uint16), both as `edge.preprocess` makes them; state: float32 [1, n] per state
    tensor; steering: float32 [1], radians.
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

    def frame(self, rgb: torch.Tensor, depth: torch.Tensor | None) -> torch.Tensor:
        """The model input [1, C, h, w], as `edge.preprocess.model_input`: RGB/255, then depth
        in metres."""
        image = rgb.to(torch.float32) / 255.0
        if depth is None:
            return image
        depth = depth.to(torch.float32).unsqueeze(1) * self.depth_units_m
        return torch.cat((image, depth), dim=1)

    def forward(self, *inputs: torch.Tensor):
        if self.uses_depth:
            rgb, depth, *state = inputs
        else:
            (rgb, *state), depth = inputs, None
        steering, next_state = self.model.step(self.frame(rgb, depth), tuple(state))
        return (steering, *next_state)
