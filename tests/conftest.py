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
