"""What an exported model says about itself, torch-free (the car reads it with onnxruntime).

The export writes one JSON entry, key `edge`, into the ONNX file's `metadata_props`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from edge.camera import Intrinsics
from edge.errors import EdgeError
from edge.preprocess import FrameSpec

METADATA_KEY = "edge"
FORMAT = "edge-onnx"
FORMAT_VERSION = 1


class MetadataError(EdgeError):
    """An ONNX file has no usable edge metadata; the message names the file and the problem."""


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str
    units: str = ""


@dataclass(frozen=True)
class StateSpec:
    """A recurrent state tensor: fed in as `input`, comes back as `output`."""

    name: str
    input: str
    output: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class ModelMetadata:
    architecture: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    state: tuple[StateSpec, ...]
    frame: FrameSpec
    steering_limits_rad: tuple[float, float]
    normalization: str
    model_config: dict
    intrinsics: Intrinsics | None = None
    checkpoint_sha256: str = ""
    package_version: str = ""
    opset: int = 0
    precision: str = "fp32"  # or "int8" (QDQ-quantized convolutions)
    training: dict = field(default_factory=dict)

    @property
    def uses_depth(self) -> bool:
        return any(spec.name == "depth" for spec in self.inputs)

    def to_json(self) -> str:
        data = asdict(self)
        data["format"], data["format_version"] = FORMAT, FORMAT_VERSION
        data["frame"] = self.frame.to_dict()
        data["intrinsics"] = self.intrinsics.to_dict() if self.intrinsics else None
        return json.dumps(data, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ModelMetadata:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise MetadataError(f"metadata is not valid JSON: {error}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise MetadataError(f"metadata is not '{FORMAT}' metadata")
        if data.get("format_version") != FORMAT_VERSION:
            raise MetadataError(
                f"metadata version {data.get('format_version')} is not supported "
                f"(this version reads {FORMAT_VERSION}); re-export the model"
            )
        try:
            return cls(
                architecture=data["architecture"],
                inputs=tuple(_tensor(item) for item in data["inputs"]),
                outputs=tuple(_tensor(item) for item in data["outputs"]),
                state=tuple(
                    StateSpec(item["name"], item["input"], item["output"], tuple(item["shape"]))
                    for item in data["state"]
                ),
                frame=FrameSpec.from_dict(data["frame"]),
                steering_limits_rad=tuple(data["steering_limits_rad"]),
                normalization=data["normalization"],
                model_config=data["model_config"],
                intrinsics=Intrinsics.from_dict(data["intrinsics"]) if data["intrinsics"] else None,
                checkpoint_sha256=data.get("checkpoint_sha256", ""),
                package_version=data.get("package_version", ""),
                opset=data.get("opset", 0),
                precision=data.get("precision", "fp32"),
                training=data.get("training", {}),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise MetadataError(f"metadata entry missing or malformed: {error}") from None


def _tensor(item: dict) -> TensorSpec:
    return TensorSpec(item["name"], tuple(item["shape"]), item["dtype"], item.get("units", ""))


def read_metadata(source) -> ModelMetadata:
    """Metadata of an ONNX file (path) or of an open onnxruntime InferenceSession."""
    if isinstance(source, str | Path):
        import onnxruntime as ort

        path = Path(source)
        if not path.is_file():
            raise MetadataError(f"{path}: no such model file")
        try:
            session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types
            message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise MetadataError(f"{path}: not a loadable ONNX model: {message}") from None
    else:
        session, path = source, "model"
    props = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in props:
        raise MetadataError(f"{path}: no '{METADATA_KEY}' metadata; was it made by edge-export?")
    try:
        return ModelMetadata.from_json(props[METADATA_KEY])
    except MetadataError as error:
        raise MetadataError(f"{path}: {error}") from None


_ONNX_TYPES = {"uint8": "tensor(uint8)", "uint16": "tensor(uint16)", "float32": "tensor(float)"}


def check_graph(metadata: ModelMetadata, session, name: str = "model") -> None:
    """The graph's real inputs and outputs (names, dtypes, shapes, of an onnxruntime session)
    against what the metadata says; MetadataError names the first difference."""
    for kind, declared, actual in (
        ("input", metadata.inputs, session.get_inputs()),
        ("output", metadata.outputs, session.get_outputs()),
    ):
        found = {item.name: item for item in actual}
        if set(found) != {spec.name for spec in declared}:
            raise MetadataError(
                f"{name}: metadata lists {kind}s {sorted(spec.name for spec in declared)}, "
                f"the graph has {sorted(found)}"
            )
        for spec in declared:
            item = found[spec.name]
            if item.type != _ONNX_TYPES.get(spec.dtype) or tuple(item.shape) != spec.shape:
                raise MetadataError(
                    f"{name}: {kind} {spec.name} is {item.type}{item.shape} in the graph but "
                    f"{spec.dtype}{list(spec.shape)} in the metadata"
                )
    names_in = {spec.name for spec in metadata.inputs}
    names_out = {spec.name for spec in metadata.outputs}
    for state in metadata.state:
        if state.input not in names_in or state.output not in names_out:
            raise MetadataError(
                f"{name}: state {state.name} has no {state.input} input or {state.output} output"
            )
    if "steering" not in names_out:
        raise MetadataError(f"{name}: the graph has no steering output")
