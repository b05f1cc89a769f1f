"""Optional int8: static QDQ quantization of the convolutions with onnxruntime's tools.

Calibration frames come from an `.npz` file holding raw camera frames at the model's raw
resolution: `rgb` uint8 [N, H, W, 3] and, for depth models, `depth` uint16 [N, H, W], in
driving order (the recurrent state is carried from frame to frame, as on the car).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

from edge.errors import EdgeError
from edge.metadata import METADATA_KEY, ModelMetadata, read_metadata
from edge.preprocess import frame_feeds


class QuantizeError(EdgeError):
    pass


@dataclass
class QuantizeReport:
    frames: int
    steering_max_abs_error_rad: float
    steering_mean_abs_error_rad: float

    def __str__(self) -> str:
        return (
            f"int8 vs fp32 over {self.frames} calibration frames: steering max abs error "
            f"{self.steering_max_abs_error_rad:.2e} rad, "
            f"mean {self.steering_mean_abs_error_rad:.2e} rad"
        )


def load_calibration(path: str | Path, metadata: ModelMetadata) -> list[dict[str, np.ndarray]]:
    """Frame feeds (without state) from the calibration file, checked against the model."""
    path = Path(path)
    if not path.is_file():
        raise QuantizeError(f"{path}: no such calibration file")
    try:
        with np.load(path) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as error:  # numpy raises several types for a bad archive
        raise QuantizeError(f"{path}: not a readable .npz file: {error}") from None
    frame = metadata.frame
    wanted = {"rgb": ((frame.raw_height, frame.raw_width, 3), np.uint8)}
    if metadata.uses_depth:
        wanted["depth"] = ((frame.raw_height, frame.raw_width), np.uint16)
    for key, (shape, dtype) in wanted.items():
        if key not in arrays:
            raise QuantizeError(f"{path}: no '{key}' array (found {', '.join(arrays) or 'none'})")
        array = arrays[key]
        if array.ndim != len(shape) + 1 or array.shape[1:] != shape or array.dtype != dtype:
            raise QuantizeError(
                f"{path}: '{key}' is {array.dtype}{list(array.shape)}, the model takes "
                f"{np.dtype(dtype).name}[N, {', '.join(map(str, shape))}]"
            )
    count = len(arrays["rgb"])
    if count == 0 or any(len(arrays[key]) != count for key in wanted):
        raise QuantizeError(f"{path}: needs the same number (≥ 1) of frames in every array")
    names = {spec.name for spec in metadata.inputs}
    depth = arrays.get("depth") if metadata.uses_depth else None
    return [frame_feeds(arrays["rgb"][i], None if depth is None else depth[i], names) for i in range(count)]


def run_sequence(session: ort.InferenceSession, metadata: ModelMetadata, frames) -> tuple[np.ndarray, list]:
    """Steps through `frames` carrying the state; returns steering and the feeds used."""
    state = {spec.input: np.zeros(spec.shape, np.float32) for spec in metadata.state}
    outputs = ["steering"] + [spec.output for spec in metadata.state]
    steering, feeds_used = [], []
    for frame in frames:
        feeds = {**frame, **state}
        feeds_used.append(feeds)
        result = session.run(outputs, feeds)
        steering.append(result[0][0])
        state = {spec.input: value for spec, value in zip(metadata.state, result[1:], strict=True)}
    return np.array(steering), feeds_used


class _Reader(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self._feeds = iter(feeds)

    def get_next(self):
        return next(self._feeds, None)


def quantize_model(fp32_path: str | Path, output_path: str | Path, calibration: str | Path) -> QuantizeReport:
    """Writes an int8 (QDQ) copy of `fp32_path`, with the same metadata, and reports the
    steering error against fp32 on the calibration frames."""
    fp32_path, output_path = Path(fp32_path), Path(output_path)
    metadata = read_metadata(fp32_path)
    frames = load_calibration(calibration, metadata)
    fp32 = ort.InferenceSession(str(fp32_path), providers=["CPUExecutionProvider"])
    reference, feeds = run_sequence(fp32, metadata, frames)
    with tempfile.TemporaryDirectory() as scratch, _quiet_root_logger():
        partial = Path(scratch) / "int8.onnx"
        quantize_static(
            fp32_path,
            partial,
            _Reader(feeds),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Conv"],
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
        )
        proto = onnx.load(partial)
        for prop in proto.metadata_props:
            if prop.key == METADATA_KEY:
                prop.value = dataclasses.replace(metadata, precision="int8").to_json()
        onnx.save(proto, partial)
        int8 = ort.InferenceSession(str(partial), providers=["CPUExecutionProvider"])
        steering, _ = run_sequence(int8, metadata, frames)
        partial.replace(output_path)
    error = np.abs(steering - reference)
    return QuantizeReport(len(frames), float(error.max()), float(error.mean()))


@contextlib.contextmanager
def _quiet_root_logger():
    """quantize_static logs advice to the root logger at WARNING on every call."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)
