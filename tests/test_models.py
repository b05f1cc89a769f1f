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


@pytest.mark.parametrize("architecture", ["dcn-lstm", "zacn-lrc"])
def test_the_authors_padding_gives_their_12_by_24_map_and_linear(intrinsics, architecture):
    """Their padded DCN/ZACN (multimodal-rgbd-agents, deformable_model_builder.py): a TF-"same"
    PaddingLayer for the nominal size before conv1-3 and padding=1 in conv1-5 (their DCN
    offset net: padding=1 from conv3 on), so at 120×212 the map is 12×24 and the readout
    Linear(8·12·24, 32); ours (TF-"same" only) gives 15×27 and Linear(3240)."""
    from edge.models.extractors import HEAD_LAYERS, authors_pads

    theirs = build_model(
        architecture,
        padded=True,
        authors_padding=True,
        intrinsics=intrinsics,
        **({"dcn_offset_relu": True} if architecture.startswith("dcn") else {"zacn_offsets": "authors"}),
    )
    ours = build_model(architecture, padded=True, intrinsics=intrinsics)
    extractor = theirs.extractor
    assert extractor.map_hw == (12, 24) and extractor.fc.in_features == 8 * 12 * 24
    assert ours.extractor.map_hw == (15, 27) and ours.extractor.fc.in_features == 3240
    # Layer by layer: the pads their layers add up to at 120×212 ((left, right, top, bottom)).
    assert authors_pads(HEAD_LAYERS[:5], (120, 212), doubled=0) == [
        (2, 3, 2, 3), (2, 3, 2, 3), (2, 2, 1, 2), (1, 1, 1, 1), (1, 1, 1, 1)
    ]  # fmt: skip
    steering, _ = theirs.step(frames_for(theirs, 1, 1)[:, 0], theirs.initial_state(1))
    assert steering.shape == (1,) and torch.isfinite(steering).all()
    # Unpadded heads are the same either way.
    plain = build_model(architecture, authors_padding=True, intrinsics=intrinsics)
    assert plain.extractor.map_hw == (5, 16)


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


@pytest.mark.parametrize("architecture", ["dcn-cfc", "zacn-lrc", "early-lstm"])
def test_the_authors_initialization_is_xavier_with_bias_001_and_zero_for_the_deformable_conv(
    intrinsics, architecture
):
    """Their BaseModel._initialize_weights: every Conv2d and Linear (heads, DCN's offset CNN,
    the CfC/LRC linears, readouts) Xavier-uniform, bias 0.01; DeformByDepthConv2d Xavier, bias 0."""
    from torch import nn

    from edge.models.deform import DeformConv2d

    torch.manual_seed(0)
    theirs = build_model(architecture, authors_init=True, intrinsics=intrinsics)
    torch.manual_seed(0)
    ours = build_model(architecture, intrinsics=intrinsics)
    layers = [m for m in theirs.modules() if isinstance(m, nn.Conv2d | nn.Linear | DeformConv2d)]
    assert len(layers) >= 7
    for module in layers:
        fan_out, fan_in = module.weight.shape[0], module.weight[0].numel()
        receptive = module.weight[0, 0].numel()
        bound = (6.0 / (fan_in + fan_out * receptive)) ** 0.5  # Xavier-uniform's
        assert module.weight.abs().max() <= bound and module.weight.abs().max() > 0.8 * bound
        assert torch.all(module.bias == (0.0 if isinstance(module, DeformConv2d) else 0.01))
    assert not all(torch.all(m.bias == 0.01) for m in ours.modules() if isinstance(m, nn.Linear))
