"""The four recurrent cores: LSTM, LTC, CfC (NCP wiring, via `ncps`) and LRC.

Every core is a cell that steps and a loop around it:
`step(x [B, F], state) -> (y [B], state)` and `forward(x [B, T, F], state) -> (y [B, T], state)`.
State is a tuple of [B, units] tensors, named by `state_names`; zeros from `initial_state`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from ncps.torch import LTC, CfC
from ncps.wirings import NCP
from torch import nn

from edge.models.config import ModelConfig

LSTM_UNITS = 64
LRC_UNITS = 64


def ncp_wiring(seed: int) -> NCP:
    """The 19-neuron NCP of the paper (12 inter, 6 command, 1 motor neuron)."""
    return NCP(
        inter_neurons=12,
        command_neurons=6,
        motor_neurons=1,
        sensory_fanout=6,
        inter_fanout=4,
        recurrent_command_synapses=6,
        motor_fanin=6,
        seed=seed,
    )


class Core(nn.Module):
    """The loop: subclasses give `step`, `state_sizes` and `state_names`."""

    state_names: tuple[str, ...] = ("h",)
    state_sizes: tuple[int, ...] = ()

    def initial_state(self, batch: int, device: torch.device | None = None) -> tuple[torch.Tensor, ...]:
        return tuple(torch.zeros(batch, size, device=device) for size in self.state_sizes)

    def step(self, x: torch.Tensor, state: tuple[torch.Tensor, ...]):
        raise NotImplementedError

    def forward(self, x: torch.Tensor, state: tuple[torch.Tensor, ...] | None = None):
        if state is None:
            state = self.initial_state(x.shape[0], x.device)
        outputs = []
        for t in range(x.shape[1]):
            y, state = self.step(x[:, t], state)
            outputs.append(y)
        return torch.stack(outputs, dim=1), state


class LSTMCore(Core):
    state_names = ("h", "c")

    def __init__(self, input_size: int):
        super().__init__()
        self.cell = nn.LSTMCell(input_size, LSTM_UNITS)
        self.readout = nn.Linear(LSTM_UNITS, 1)
        self.state_sizes = (LSTM_UNITS, LSTM_UNITS)

    def step(self, x, state):
        h, c = self.cell(x, state)
        return self.readout(h).squeeze(1), (h, c)


class NCPCore(Core):
    """LTC or CfC on the NCP wiring; the output is the motor neuron.

    The cell of the `ncps` wrapper steps; its sequence loop is the same loop as ours (the tests
    check both against each other). State layouts differ: LTC keeps the motor neuron first, CfC
    last; nothing outside the cell depends on it.
    """

    def __init__(self, kind: str, input_size: int, config: ModelConfig):
        super().__init__()
        wiring = ncp_wiring(config.wiring_seed)
        if kind == "ltc":
            self.rnn = LTC(input_size, wiring, batch_first=True, ode_unfolds=config.ltc_ode_unfolds)
        else:
            self.rnn = CfC(input_size, wiring, batch_first=True)
        self.state_sizes = (wiring.units,)

    def step(self, x, state):
        (h,) = state
        y, h = self.rnn.rnn_cell(x, h, 1.0)
        return y.squeeze(1), (h,)


class LRCCell(nn.Module):
    """Liquid-resistance liquid-capacitance cell (Farsang et al. 2024), from its equations.

    Per step, with input x̃ = x·w_in + b_in and state v:
      S = σ(sensory_sigma (x̃_i − sensory_mu)), R = σ(sigma (v_i − mu))
      g = softplus(gleak) + Σ_i h R + Σ_i sensory_h S
      f = softplus(gleak) + Σ_i softplus(w) R + Σ_i softplus(sensory_w) S
      ε = σ(W_e [v; x̃] + b_e)  (asymmetric)  or  σ(z + s) − σ(z − s)  (symmetric)
      v ← v + ε ⊙ (−v ⊙ σ(f) + vleak ⊙ tanh(g))
    """

    def __init__(self, input_size: int, units: int, elastance: str = "asymmetric"):
        super().__init__()
        self.input_size, self.units, self.elastance = input_size, units, elastance

        def uniform(low: float, high: float, *shape: int) -> nn.Parameter:
            return nn.Parameter(torch.empty(*shape).uniform_(low, high))

        def orthogonal(*shape: int) -> nn.Parameter:
            return nn.Parameter(nn.init.orthogonal_(torch.empty(*shape)))

        self.input_w = nn.Parameter(torch.ones(input_size))
        self.input_b = nn.Parameter(torch.zeros(input_size))
        self.sensory_sigma = uniform(3, 8, input_size, units)
        self.sensory_mu = uniform(0.3, 0.8, input_size, units)
        self.sensory_w = uniform(0.001, 1, input_size, units)
        self.sensory_h = orthogonal(input_size, units)
        self.sigma = uniform(3, 8, units, units)
        self.mu = uniform(0.3, 0.8, units, units)
        self.w = uniform(0.001, 1, units, units)
        self.h = orthogonal(units, units)
        self.gleak = uniform(0.001, 1, units)
        self.vleak = uniform(-0.2, 0.2, units)
        self.elastance_layer = nn.Linear(units + input_size, units)
        if elastance == "symmetric":
            self.elastance_spread = nn.Parameter(torch.ones(units))

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        x = x * self.input_w + self.input_b
        sensory = torch.sigmoid(self.sensory_sigma * (x.unsqueeze(-1) - self.sensory_mu))
        recurrent = torch.sigmoid(self.sigma * (v.unsqueeze(-1) - self.mu))
        leak = F.softplus(self.gleak)
        g = leak + (self.h * recurrent).sum(1) + (self.sensory_h * sensory).sum(1)
        f = leak + (F.softplus(self.w) * recurrent).sum(1) + (F.softplus(self.sensory_w) * sensory).sum(1)
        z = self.elastance_layer(torch.cat((v, x), dim=1))
        if self.elastance == "symmetric":
            epsilon = torch.sigmoid(z + self.elastance_spread) - torch.sigmoid(z - self.elastance_spread)
        else:
            epsilon = torch.sigmoid(z)
        return v + epsilon * (-v * torch.sigmoid(f) + self.vleak * torch.tanh(g))


class LRCCore(Core):
    def __init__(self, input_size: int, config: ModelConfig):
        super().__init__()
        self.cell = LRCCell(input_size, LRC_UNITS, config.lrc_elastance)
        self.readout = nn.Linear(LRC_UNITS, 1)
        self.state_sizes = (LRC_UNITS,)

    def step(self, x, state):
        (v,) = state
        v = self.cell(x, v)
        return self.readout(v).squeeze(1), (v,)


def build_core(config: ModelConfig, input_size: int) -> Core:
    if config.core == "lstm":
        return LSTMCore(input_size)
    if config.core in ("ltc", "cfc"):
        return NCPCore(config.core, input_size, config)
    return LRCCore(input_size, config)
