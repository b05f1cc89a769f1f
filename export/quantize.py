"""Optional int8: static QDQ quantization of the convolutions with onnxruntime's tools.

Calibration frames come from a recorded episode (`edge-run --record`, the simulator's
episodes) or an `.npz` file holding raw camera frames at the model's raw resolution: `rgb`
uint8 [N, H, W, 3] and, for depth models, `depth` uint16 [N, H, W], in driving order (the
recurrent state is carried from frame to frame, as on the car). The first 256 of each are
used; the activations' ranges are those the calibration frames reach, so calibrate on drives
in the conditions the car will meet and check the error on one it did not see
(`python -m benchmarks.int8`): for the bundled RGB-LSTM the held-out error moved by up to
40× with the choice of calibration episodes (docs/benchmarks.md).

What is quantized, and why (measured with onnxruntime on 2 cores, docs/benchmarks.md): the
convolutions that read another convolution's ReLU, with those ReLUs, so that onnxruntime
fuses each layer into one `QLinearConv` and a head runs from layer to layer in uint8 with no
Dequantize → Relu → Quantize between them. A stack's first convolution stays float: it reads
the network's own input (the frames cast and scaled), which quantized would run that scaling
on onnxruntime's channels-last layout (a `Div` of 0.8 ms for EARLY-LSTM's 100 K values), and
on 1–4 input channels int8 buys nothing there (0.32 against 0.33 ms).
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

from edge.episodes import EpisodeError, iter_chunks, read_episode_meta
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


CALIBRATION_FRAMES = 256  # the first frames of the file or episode, in driving order


def load_calibration(
    path: str | Path, metadata: ModelMetadata, frames: int = CALIBRATION_FRAMES
) -> list[dict[str, np.ndarray]]:
    """Frame feeds (without state) from the calibration `.npz` or recorded episode (its first
    `frames` frames), checked against the model."""
    path = Path(path)
    if path.is_dir():
        arrays = _episode_arrays(path, metadata, frames)
    elif path.is_file():
        try:
            with np.load(path) as data:
                arrays = {key: data[key][:frames] for key in data.files}
        except Exception as error:  # numpy raises several types for a bad archive
            raise QuantizeError(f"{path}: not a readable .npz file: {error}") from None
    else:
        raise QuantizeError(f"{path}: no such calibration file or episode directory")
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


def _episode_arrays(directory: Path, metadata: ModelMetadata, frames: int) -> dict[str, np.ndarray]:
    """The first `frames` frames of a recorded episode (edge-run --record, the simulator)."""
    try:
        meta = read_episode_meta(directory)
        if metadata.uses_depth and not meta.get("has_depth"):
            raise QuantizeError(f"{directory}: recorded without depth; the model takes depth frames")
        if metadata.uses_depth and (
            meta.get("depth_aligned_to_color") != metadata.frame.depth_aligned_to_color
            or meta.get("depth_units_m") != metadata.frame.depth_units_m
        ):
            recorded = _depth_words(meta["depth_aligned_to_color"], meta["depth_units_m"])
            wanted = _depth_words(metadata.frame.depth_aligned_to_color, metadata.frame.depth_units_m)
            raise QuantizeError(f"{directory}: depth {recorded}, the model takes depth {wanted}")
        keys = ["rgb", "depth"] if metadata.uses_depth else ["rgb"]
        parts: dict[str, list[np.ndarray]] = {key: [] for key in keys}
        count = 0
        for chunk in iter_chunks(directory):
            for key in keys:
                parts[key].append(chunk[key][: frames - count])
            count += len(parts["rgb"][-1])
            if count >= frames:
                break
    except EpisodeError as error:
        raise QuantizeError(str(error)) from None
    if not parts["rgb"]:
        raise QuantizeError(f"{directory}: the episode has no frames")
    return {key: np.concatenate(arrays) for key, arrays in parts.items()}


def _depth_words(aligned: bool, units_m: float) -> str:
    return f"{'aligned to color' if aligned else 'unaligned'} in units of {units_m * 1000:g} mm"


class _Reader(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self._feeds = iter(feeds)

    def get_next(self):
        return next(self._feeds, None)


def quantize_model(
    fp32_path: str | Path,
    output_path: str | Path,
    calibration: str | Path | list[str | Path],
    frames: int = CALIBRATION_FRAMES,
) -> QuantizeReport:
    """Writes an int8 (QDQ) copy of `fp32_path`, with the same metadata, and reports the
    steering error against fp32 on the calibration frames. `calibration`: one or more
    episodes or `.npz` files (the first `frames` of each, each its own sequence); the
    activations' ranges are what they saw, so give drives in the conditions the car meets."""
    fp32_path, output_path = Path(fp32_path), Path(output_path)
    metadata = read_metadata(fp32_path)
    sources = [calibration] if isinstance(calibration, str | Path) else list(calibration)
    sequences = [load_calibration(source, metadata, frames) for source in sources]
    fp32 = ort.InferenceSession(str(fp32_path), providers=["CPUExecutionProvider"])
    runs = [run_sequence(fp32, metadata, sequence) for sequence in sequences]
    reference = np.concatenate([steering for steering, _ in runs])
    feeds = [feed for _, used in runs for feed in used]
    quantized = _inner_convolutions(onnx.load(fp32_path, load_external_data=False))
    with tempfile.TemporaryDirectory() as scratch, _quiet_root_logger():
        partial = Path(scratch) / "int8.onnx"
        quantize_static(
            fp32_path,
            partial,
            _Reader(feeds),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Conv", "Relu"],
            nodes_to_quantize=quantized,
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
        steering = np.concatenate([run_sequence(int8, metadata, sequence)[0] for sequence in sequences])
        partial.replace(output_path)
    error = np.abs(steering - reference)
    return QuantizeReport(len(reference), float(error.max()), float(error.mean()))


def _inner_convolutions(model: onnx.ModelProto) -> list[str]:
    """The nodes to quantize: each `Conv` whose input comes from a `Relu` (through zero
    padding), with the `Relu` that follows it. (The padded heads' `Pad` stays float between a
    Dequantize and a Quantize: its pads are computed in the exported graph, so onnxruntime
    cannot fold it into the convolution.)"""
    producer = {output: node for node in model.graph.node for output in node.output}
    readers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)

    quantized = []
    for conv in (node for node in model.graph.node if node.op_type == "Conv"):
        source = producer.get(conv.input[0])
        while source is not None and source.op_type == "Pad":
            source = producer.get(source.input[0])
        if source is not None and source.op_type == "Relu":
            relus = [node.name for node in readers.get(conv.output[0], []) if node.op_type == "Relu"]
            quantized += [conv.name, *relus]
    return quantized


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
