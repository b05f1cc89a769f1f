"""All 20 architectures: shapes, step = forward, learning, and clear errors."""

from __future__ import annotations

import pytest
import torch

from edge.models import ARCHITECTURES, ModelConfig, ModelConfigError, build_model, parameter_count

STEPS = 16


def frames_for(model, batch: int, steps: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    config = model.config
    rgb = torch.rand(batch, steps, 3, config.input_height, config.input_width, generator=generator)
    if config.in_channels == 3:
        return rgb
    # A tilted floor plus noise, in metres: ZACN sees real geometry, not a constant.
    rows = torch.linspace(3.0, 0.5, config.input_height).view(1, 1, 1, -1, 1)
    depth = rows + 0.2 * torch.rand(
        batch, steps, 1, config.input_height, config.input_width, generator=generator
    )
    return torch.cat((rgb, depth.expand(batch, steps, 1, -1, config.input_width)), dim=2)


@pytest.fixture(params=ARCHITECTURES)
def model(request, intrinsics):
    torch.manual_seed(0)
    return build_model(request.param, intrinsics=intrinsics)


def test_sixteen_steps_equal_one_sixteen_step_forward(model):
    model.eval()
    frames = frames_for(model, batch=2, steps=STEPS)
    with torch.no_grad():
        sequence, final_state = model(frames, model.initial_state(2))
        state = model.initial_state(2)
        stepped = []
        for t in range(STEPS):
            steering, state = model.step(frames[:, t], state)
            stepped.append(steering)
    assert sequence.shape == (2, STEPS)
    assert torch.stack(stepped, dim=1).sub(sequence).abs().max() <= 1e-5
    for ours, theirs in zip(state, final_state, strict=True):
        assert ours.sub(theirs).abs().max() <= 1e-5


def test_shapes_of_outputs_and_state(model):
    state = model.initial_state(3)
    assert tuple(s.shape for s in state) == tuple((3, size) for size in model.state_sizes)
    assert len(model.state_names) == len(state)
    steering, next_state = model.step(frames_for(model, 3, 1)[:, 0], state)
    assert steering.shape == (3,)
    assert all(torch.isfinite(s).all() for s in (steering, *next_state))


def test_a_few_optimizer_steps_lower_the_loss(model):
    frames = frames_for(model, batch=2, steps=4, seed=1)
    # A steady left turn with some variation: far from the near-zero output at initialization.
    target = torch.tensor([[0.9, 0.8, 0.7, 0.6], [0.6, 0.7, 0.9, 0.8]])
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3, eps=1e-7)
    losses = []
    for _ in range(8):
        optimizer.zero_grad()
        steering, _ = model(frames)
        loss = torch.mean((steering - target) ** 2)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]


def test_padded_heads_build_and_step(intrinsics):
    for architecture in ("early-lstm", "late-cfc", "dcn-lrc", "zacn-ltc"):
        padded = build_model(architecture, padded=True, intrinsics=intrinsics)
        unpadded = build_model(architecture, intrinsics=intrinsics)
        assert parameter_count(padded) > parameter_count(unpadded)
        steering, _ = padded.step(frames_for(padded, 1, 1)[:, 0], padded.initial_state(1))
        assert steering.shape == (1,)


def test_early_lstm_parameter_count_is_the_authors():
    assert parameter_count(build_model("early-lstm")) == 259_541


def test_unknown_architecture_names_the_choices():
    with pytest.raises(ModelConfigError, match="unknown 'early-gru'.*early-lstm"):
        ModelConfig("early-gru")


def test_zacn_without_intrinsics_is_refused():
    with pytest.raises(ModelConfigError, match="intrinsics"):
        build_model("zacn-lstm")


def test_frames_of_the_wrong_shape_are_refused():
    model = build_model("rgb-lstm")
    with pytest.raises(ValueError, match=r"expected frames of shape \[B, T, 3, 120, 212\]"):
        model(torch.zeros(1, 2, 4, 120, 212))
