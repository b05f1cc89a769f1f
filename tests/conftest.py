"""Shared fixtures: the camera of the tests, a virtual VESC on a pseudo-terminal, an exported model."""

from __future__ import annotations

import pytest

from edge.camera import D435I_NOMINAL, Intrinsics
from tests.support import RawVesc


@pytest.fixture
def intrinsics() -> Intrinsics:
    """A D435i-like color camera at 848×480 (69°×42° field of view)."""
    return D435I_NOMINAL


@pytest.fixture
def wire():
    """The VESC's end of a pseudo-terminal, decoded from the raw bytes: `wire.port` is what
    the runtime opens."""
    with RawVesc() as wire:
        yield wire


@pytest.fixture(scope="session")
def exported_model(tmp_path_factory):
    """An (untrained) EARLY-LSTM exported for 424×240 frames downscaled 2× (212×120 input)."""
    import torch

    from edge.models import build_model, save_checkpoint
    from edge.preprocess import FrameSpec
    from export.onnx_export import export_checkpoint

    directory = tmp_path_factory.mktemp("model")
    torch.manual_seed(0)
    spec = FrameSpec(raw_width=424, raw_height=240, downscale=2)
    checkpoint = save_checkpoint(
        directory / "early-lstm.pt", build_model("early-lstm"), facts={"frame_spec": spec.to_dict()}
    )
    export_checkpoint(checkpoint, directory / "early-lstm.onnx", parity_steps=2)
    return directory / "early-lstm.onnx"


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Expert laps of four shipped tracks (two reversed) seen by a 128×96 camera, built 2× down
    (64×48 model input): a dataset of four recordings for training and analysis tests."""
    pytest.importorskip("pybullet")
    from edge.data.build import build_dataset
    from edge.data.formats.episode import episode_recording
    from edge.sim.camera_model import CameraModel
    from edge.sim.generate import expert_episode
    from edge.sim.track import Track

    root = tmp_path_factory.mktemp("train")
    camera = CameraModel(width=128, height=96)
    episodes = []
    for index, name in enumerate(["oval", "kidney", "hairpin", "chicane"]):
        track = Track.load(name)
        episodes.append(
            expert_episode(track if index % 2 else track.reversed(), root / "ep", camera, 0.12, seed=index)
        )
    build_dataset([episode_recording(e) for e in episodes], root / "dataset", downscale=2)
    return root / "dataset"
