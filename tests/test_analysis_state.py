"""`python -m edge.analysis state`: a model whose state drifts beyond the training windows is
told from one that holds it, on whole stretches of a dataset's recordings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from edge.analysis.__main__ import main
from edge.analysis.state import WINDOW, drift_table, state_drift


class Counter(torch.nn.Module):
    """Steers by how many frames its state has seen (`rate` rad a frame): the longer the state
    runs, the further off it is, as a core whose state drifts."""

    def __init__(self, rate: float):
        super().__init__()
        self.rate = rate
        self.config = type("Config", (), {"uses_depth": True})()

    def forward(self, frames, state=None):
        steps = frames.shape[1]
        return self.rate * torch.arange(1, steps + 1, dtype=torch.float32)[None, :, None], None


def _recordings(dataset: Path) -> list[int]:
    return [
        recording["index"] for recording in json.loads((dataset / "manifest.json").read_text())["recordings"]
    ]


def test_a_drifting_state_is_told_from_one_that_holds(tiny_dataset):
    recordings = _recordings(tiny_dataset)
    drifting = state_drift(Counter(0.01), tiny_dataset, recordings, length=4 * WINDOW)
    steady = state_drift(Counter(0.0), tiny_dataset, recordings, length=4 * WINDOW)
    assert drifting["spans"] >= 1 and steady["spans"] == drifting["spans"]
    # Carried, the error grows quarter by quarter; zeroed every window, it does not.
    assert drifting["carried"][3] > drifting["carried"][1] > drifting["windowed"][1]
    assert drifting["windowed"][3] == pytest.approx(drifting["windowed"][1], rel=0.5)
    assert drifting["ratio"] > 1.5 and steady["ratio"] == pytest.approx(1.0)
    table = drift_table({"drifting": drifting, "steady": steady}, 4 * WINDOW)
    assert "| drifting |" in table and "**drifts** |" in table.split("| steady |")[0]
    assert table.split("| steady |")[1].splitlines()[0].endswith("| holds |")


def test_the_state_is_zeroed_at_the_models_own_training_windows(tiny_dataset, tmp_path, capsys):
    from edge.models import build_model, save_checkpoint

    recordings = _recordings(tiny_dataset)
    short = state_drift(Counter(0.01), tiny_dataset, recordings, length=4 * WINDOW, window=WINDOW // 2)
    long = state_drift(Counter(0.01), tiny_dataset, recordings, length=4 * WINDOW)
    assert short["window"] == WINDOW // 2 and long["window"] == WINDOW
    assert short["windowed"][1] < long["windowed"][1] and short["carried"] == long["carried"]
    # The command takes the window from the checkpoint's training settings: 8 frames allow a
    # 16-frame stretch (two windows), which 16-frame windows refuse.
    model = build_model("early-lstm", padded=True, input_height=48, input_width=64)
    facts = {"split": {"test": recordings}, "training": {"sequence": 8}}
    checkpoint = save_checkpoint(tmp_path / "best.pt", model, facts=facts)
    assert main(["state", str(checkpoint), "--dataset", str(tiny_dataset), "--length", "16"]) == 0
    assert " | 8 | " in capsys.readouterr().out
    del facts["training"]
    save_checkpoint(checkpoint, model, facts=facts)
    assert main(["state", str(checkpoint), "--dataset", str(tiny_dataset), "--length", "16"]) == 2
    assert "at least 32 frames" in capsys.readouterr().err


def test_the_state_command_refuses_a_stretch_longer_than_the_recordings(tiny_dataset, tmp_path, capsys):
    from edge.models import build_model, save_checkpoint

    model = build_model("early-lstm", padded=True, input_height=48, input_width=64)
    checkpoint = save_checkpoint(
        tmp_path / "best.pt", model, facts={"split": {"test": _recordings(tiny_dataset)}}
    )
    argv = ["state", str(checkpoint), "--dataset", str(tiny_dataset), "--length", "1000"]
    assert main(argv) == 2 and "no stretch of 1000 frames" in capsys.readouterr().err
    assert main([*argv[:-1], "8"]) == 2 and "at least 32 frames" in capsys.readouterr().err
    out = tmp_path / "drift.md"
    assert main([*argv[:-1], "32", "--out", str(out)]) == 0
    assert "| early-lstm (" in out.read_text() and out.read_text() in capsys.readouterr().out
    save_checkpoint(tmp_path / "bare.pt", model)
    assert main(["state", str(tmp_path / "bare.pt"), "--dataset", str(tiny_dataset)]) == 2
    assert "names no test recordings" in capsys.readouterr().err
