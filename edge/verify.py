"""Re-checks an exported file with onnxruntime only (no torch): usable on the car."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from edge.camera import nominal_depth_to_color
from edge.errors import EdgeError
from edge.metadata import MetadataError, ModelMetadata, check_graph, read_metadata
from edge.preprocess import frame_feeds
from edge.synthetic_frames import synthetic_frames


class VerifyError(EdgeError):
    """The file is not a usable edge model; the message says why."""


@dataclass
class VerifyReport:
    metadata: ModelMetadata
    steps: int
    steering_rad: list[float]

    def __str__(self) -> str:
        meta = self.metadata
        inputs = ", ".join(f"{t.name} {t.dtype}{list(t.shape)}" for t in meta.inputs)
        return (
            f"{meta.architecture}: metadata consistent; inputs {inputs}; "
            f"{self.steps} steps ran with the state fed back, steering "
            + ", ".join(f"{value:+.4f}" for value in self.steering_rad)
            + " rad"
        )


def verify_model(path: str | Path, steps: int = 3) -> VerifyReport:
    path = Path(path)
    try:
        metadata = read_metadata(path)
    except MetadataError as error:
        raise VerifyError(str(error)) from None
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    try:
        check_graph(metadata, session, str(path))
    except MetadataError as error:
        raise VerifyError(str(error)) from None
    frame = metadata.frame
    expected_rgb = (1, frame.raw_height, frame.raw_width, 3)
    rgb_spec = next((spec for spec in metadata.inputs if spec.name == "rgb"), None)
    if rgb_spec is None or rgb_spec.shape != expected_rgb:
        raise VerifyError(f"{path}: rgb input should be {list(expected_rgb)} for the frame spec {frame}")

    state = {spec.input: np.zeros(spec.shape, np.float32) for spec in metadata.state}
    outputs = [spec.name for spec in metadata.outputs]
    steering_values = []
    calibration = nominal_depth_to_color(frame.model_width, frame.model_height, frame.depth_units_m)
    for rgb, depth in synthetic_frames(frame, steps, seed=2):
        names = {spec.name for spec in metadata.inputs}
        feeds = {**frame_feeds(rgb, depth if metadata.uses_depth else None, names, calibration), **state}
        results = dict(zip(outputs, session.run(outputs, feeds), strict=True))
        steering = results["steering"]
        if steering.shape != (1,) or not np.isfinite(steering).all():
            raise VerifyError(f"{path}: steering output is {steering!r}, expected one finite value")
        steering_values.append(float(steering[0]))
        for spec in metadata.state:
            value = results[spec.output]
            if value.shape != spec.shape or value.dtype != np.float32 or not np.isfinite(value).all():
                raise VerifyError(f"{path}: {spec.output} does not round-trip into {spec.input}")
            state[spec.input] = value
    return VerifyReport(metadata, steps, steering_values)
