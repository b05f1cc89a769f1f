"""A steering policy: one feature extractor and one recurrent core."""

from __future__ import annotations

import torch
from torch import nn

from edge.models.config import ModelConfig
from edge.models.cores import build_core
from edge.models.deform import DeformConv2d
from edge.models.extractors import build_extractor

State = tuple[torch.Tensor, ...]


class Policy(nn.Module):
    """Frames in (float RGB in [0, 1], then depth in metres), steering angle (rad) out.

    - `forward(frames [B, T, C, H, W], state=None) -> (steering [B, T], state)` for training;
    - `step(frame [B, C, H, W], state) -> (steering [B], state)` for deployment;
    - `initial_state(batch)`: the zero state, a tuple named by `state_names`.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.extractor = build_extractor(config)
        self.core = build_core(config, self.extractor.features)
        if config.authors_init:
            authors_initialization(self)

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.core.state_names

    @property
    def state_sizes(self) -> tuple[int, ...]:
        return self.core.state_sizes

    def initial_state(self, batch: int = 1) -> State:
        return self.core.initial_state(batch, next(self.parameters()).device)

    def _check_frames(self, frames: torch.Tensor, dims: int) -> None:
        expected = (self.config.in_channels, self.config.input_height, self.config.input_width)
        if frames.dim() != dims or tuple(frames.shape[-3:]) != expected:
            raise ValueError(
                f"{self.config.architecture}: expected frames of shape "
                f"[{'B, T, ' if dims == 5 else 'B, '}{', '.join(map(str, expected))}], "
                f"got {list(frames.shape)}"
            )

    def forward(self, frames: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State]:
        self._check_frames(frames, 5)
        batch, steps = frames.shape[:2]
        features = self.extractor(frames.flatten(0, 1)).view(batch, steps, -1)
        return self.core(features, state)

    def step(self, frame: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        self._check_frames(frame, 4)
        return self.core.step(self.extractor(frame), state)


def authors_initialization(model: nn.Module) -> None:
    """The authors' initialization (`BaseModel._initialize_weights` and `DeformByDepthConv2d`
    in clementlarisa/multimodal-rgbd-agents): every Conv2d and Linear Xavier-uniform with bias
    0.01, the deformable convolution Xavier-uniform with bias 0. LSTM weights, the LTC's and
    the LRC's own parameters keep their initialization, as in theirs."""
    for module in model.modules():
        if isinstance(module, nn.Conv2d | nn.Linear):
            nn.init.xavier_uniform_(module.weight)
            if module.bias is not None:
                nn.init.constant_(module.bias, 0.01)
        elif isinstance(module, DeformConv2d):
            nn.init.xavier_uniform_(module.weight)
            nn.init.zeros_(module.bias)


def build_model(architecture: str | ModelConfig = "early-lstm", **options) -> Policy:
    """Builds one of the 20 architectures by name (e.g. `zacn-lrc`) or from a config."""
    config = architecture if isinstance(architecture, ModelConfig) else ModelConfig(architecture, **options)
    return Policy(config)


def parameter_count(model: nn.Module) -> int:
    """Trainable parameters (the NCP sparsity masks are frozen parameters, not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
