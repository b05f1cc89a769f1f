"""Checkpoint files: round trip, and a clear error for every kind of bad file."""

from __future__ import annotations

import pickle

import pytest
import torch

from edge.models import CheckpointError, build_model, load_checkpoint, save_checkpoint


def test_round_trip_keeps_config_facts_and_weights(tmp_path, intrinsics):
    model = build_model("zacn-lrc", normalization="both", padded=True, intrinsics=intrinsics)
    path = save_checkpoint(tmp_path / "model.pt", model, facts={"dataset": "sim-v1", "epoch": 7})
    loaded = load_checkpoint(path)
    assert loaded.model.config == model.config
    assert loaded.facts == {"dataset": "sim-v1", "epoch": 7}
    for name, tensor in model.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[name], tensor), name


def test_file_is_readable_with_weights_only(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", build_model("rgb-cfc"))
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "edge-checkpoint"


def test_missing_file_is_named(tmp_path):
    with pytest.raises(CheckpointError, match="nope.pt: no such checkpoint file"):
        load_checkpoint(tmp_path / "nope.pt")


def test_truncated_file_is_reported(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", build_model("early-lstm"))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="model.pt: not a readable checkpoint"):
        load_checkpoint(path)


def test_garbage_file_is_reported(tmp_path):
    path = tmp_path / "model.pt"
    path.write_bytes(b"this is not a checkpoint at all" * 10)
    with pytest.raises(CheckpointError, match="model.pt"):
        load_checkpoint(path)


class Payload:
    def __reduce__(self):
        return (print, ("arbitrary code ran",))


def test_pickled_objects_are_never_unpickled(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save({"format": "edge-checkpoint", "state_dict": Payload()}, path, pickle_module=pickle)
    with pytest.raises(CheckpointError, match="evil.pt: refused to load"):
        load_checkpoint(path)
    assert "arbitrary code ran" not in capsys.readouterr().out


def test_weights_of_another_architecture_are_reported(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", build_model("early-lstm"))
    payload = torch.load(path, weights_only=True)
    payload["state_dict"] = build_model("early-cfc").state_dict()
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="weights do not match architecture early-lstm"):
        load_checkpoint(path)


def test_unknown_architecture_in_the_file_is_reported(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", build_model("early-lstm"))
    payload = torch.load(path, weights_only=True)
    payload["config"] = payload["config"].replace("early-lstm", "early-gru")
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="invalid model config: architecture: unknown 'early-gru'"):
        load_checkpoint(path)


def test_a_plain_torch_file_is_not_mistaken_for_a_checkpoint(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save(build_model("early-lstm").state_dict(), path)
    with pytest.raises(CheckpointError, match="not an edge checkpoint"):
        load_checkpoint(path)
