"""The LRC cell against one step computed here by hand, neuron by neuron."""

from __future__ import annotations

import math

import pytest
import torch

from edge.models.cores import LRCCell


def sigmoid(x: float) -> float:
    return 1 / (1 + math.exp(-x))


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def hand_step(cell: LRCCell, x: list[float], v: list[float]) -> list[float]:
    p = {name: t.detach().double().tolist() for name, t in cell.named_parameters()}
    inputs, units = cell.input_size, cell.units
    xt = [x[i] * p["input_w"][i] + p["input_b"][i] for i in range(inputs)]
    we, be = p["elastance_layer.weight"], p["elastance_layer.bias"]
    out = []
    for j in range(units):
        g = f = softplus(p["gleak"][j])
        for i in range(units):
            r = sigmoid(p["sigma"][i][j] * (v[i] - p["mu"][i][j]))
            g += p["h"][i][j] * r
            f += softplus(p["w"][i][j]) * r
        for i in range(inputs):
            s = sigmoid(p["sensory_sigma"][i][j] * (xt[i] - p["sensory_mu"][i][j]))
            g += p["sensory_h"][i][j] * s
            f += softplus(p["sensory_w"][i][j]) * s
        z = be[j] + sum(we[j][k] * value for k, value in enumerate(v + xt))
        if cell.elastance == "symmetric":
            spread = p["elastance_spread"][j]
            epsilon = sigmoid(z + spread) - sigmoid(z - spread)
        else:
            epsilon = sigmoid(z)
        out.append(v[j] + epsilon * (-v[j] * sigmoid(f) + p["vleak"][j] * math.tanh(g)))
    return out


@pytest.mark.parametrize("elastance", ["asymmetric", "symmetric"])
def test_one_step_matches_the_equations(elastance):
    torch.manual_seed(3)
    cell = LRCCell(input_size=2, units=3, elastance=elastance)
    with torch.no_grad():  # move every parameter off its default so each one matters
        for parameter in cell.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.3)
    x, v = [0.7, -1.2], [0.1, -0.4, 0.9]
    ours = cell(torch.tensor([x]), torch.tensor([v]))[0].tolist()
    assert ours == pytest.approx(hand_step(cell, x, v), abs=1e-6)


def test_initialization_ranges():
    cell = LRCCell(input_size=4, units=8)
    assert 0.001 <= cell.gleak.min() and cell.gleak.max() <= 1
    assert -0.2 <= cell.vleak.min() and cell.vleak.max() <= 0.2
    assert 3 <= cell.sigma.min() and cell.sigma.max() <= 8
    assert 0.3 <= cell.mu.min() and cell.mu.max() <= 0.8
    # orthogonal recurrent h: hᵀh = I
    assert torch.allclose(cell.h.T @ cell.h, torch.eye(8), atol=1e-5)
