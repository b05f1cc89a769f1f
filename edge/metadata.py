"""What an exported model says about itself, torch-free (the car reads it with onnxruntime).

The export writes one JSON entry, key `edge`, into the ONNX file's `metadata_props`.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from edge.camera import Intrinsics
from edge.errors import EdgeError
from edge.preprocess import ALIGN_AT, FILTERS, LEGACY_FILTER, FrameSpec

METADATA_KEY = "edge"
FORMAT = "edge-onnx"
FORMAT_VERSION = 1
_MISSING = object()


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

    @property
    def trained_duty(self) -> float | None:
        """The duty the model was trained at (its training facts, from the dataset's
        recordings), or None where they do not say (trained before the fact existed, or a real
        car's mixed drives): what a simulated drive goes at unless told otherwise."""
        duty = self.training.get("duty")
        if isinstance(duty, bool) or not isinstance(duty, int | float):
            return None
        return float(duty)

    def to_json(self) -> str:
        data = asdict(self)
        data["format"], data["format_version"] = FORMAT, FORMAT_VERSION
        data["frame"] = self.frame.to_dict()
        data["intrinsics"] = self.intrinsics.to_dict() if self.intrinsics else None
        return json.dumps(data, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ModelMetadata:
        """Parses and validates the metadata: every field's type and range, and the fields
        against each other; MetadataError names the first field that is wrong."""
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, TypeError) as error:
            raise MetadataError(f"metadata is not valid JSON: {error}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise MetadataError(f"metadata is not '{FORMAT}' metadata")
        if data.get("format_version") != FORMAT_VERSION:
            raise MetadataError(
                f"metadata version {data.get('format_version')} is not supported "
                f"(this version reads {FORMAT_VERSION}); re-export the model"
            )
        fields = _Fields(data)
        intrinsics = fields.get("intrinsics", (dict, type(None)))
        metadata = cls(
            architecture=fields.name("architecture"),
            inputs=tuple(_tensor(item, f"inputs[{i}]") for i, item in enumerate(fields.get("inputs", list))),
            outputs=tuple(
                _tensor(item, f"outputs[{i}]") for i, item in enumerate(fields.get("outputs", list))
            ),
            state=tuple(_state(item, f"state[{i}]") for i, item in enumerate(fields.get("state", list))),
            frame=_frame(fields.get("frame", dict)),
            steering_limits_rad=_steering_limits(fields.get("steering_limits_rad", list)),
            normalization=fields.choice("normalization", NORMALIZATIONS),
            model_config=fields.get("model_config", dict),
            intrinsics=None if intrinsics is None else _intrinsics(intrinsics),
            checkpoint_sha256=fields.get("checkpoint_sha256", str, ""),
            package_version=fields.get("package_version", str, ""),
            opset=fields.integer("opset", 0, MAX_OPSET, 0),
            precision=fields.choice("precision", PRECISIONS, "fp32"),
            training=fields.get("training", dict, {}),
        )
        metadata.check()
        return metadata

    def check(self) -> None:
        """The fields against each other: what the car feeds and reads must be declared once,
        with the shapes the frame spec implies."""
        frame, inputs = self.frame, {spec.name: spec for spec in self.inputs}
        outputs = {spec.name: spec for spec in self.outputs}
        for kind, specs, names in (("inputs", self.inputs, inputs), ("outputs", self.outputs, outputs)):
            if len(names) != len(specs):
                raise MetadataError(f"metadata {kind}: a name is listed twice ({[s.name for s in specs]})")
        expected = {"rgb": ((1, frame.raw_height, frame.raw_width, 3), "uint8")}
        if "depth" in inputs:
            expected["depth"] = ((1, frame.raw_height, frame.raw_width), "uint16")
            expected["depth_bytes"] = ((1, frame.raw_height, 2 * frame.raw_width), "uint8")
            if frame.aligns_in_graph:
                expected["depth_to_color"] = ((3, 4), "float32")
        states = {state.input: state for state in self.state}
        for spec in self.inputs:
            shape, dtype = expected.get(spec.name) or (
                (states[spec.name].shape, "float32") if spec.name in states else (None, None)
            )
            if shape is None:
                raise MetadataError(
                    f"metadata inputs: {spec.name!r} is neither a camera frame (rgb, depth, depth_bytes), "
                    "the camera's depth_to_color (where the frame spec aligns depth at model resolution) "
                    "nor a state input; the car cannot feed it"
                )
            if (spec.shape, spec.dtype) != (shape, dtype):
                raise MetadataError(
                    f"metadata inputs: {spec.name} is {spec.dtype}{list(spec.shape)}, but the frame spec "
                    f"and state say {dtype}{list(shape)}"
                )
        if "rgb" not in inputs:
            raise MetadataError("metadata inputs: no rgb input")
        if "depth" in inputs and frame.aligns_in_graph and "depth_to_color" not in inputs:
            raise MetadataError(
                "metadata inputs: the frame spec aligns depth at model resolution, "
                "but there is no depth_to_color input"
            )
        steering = outputs.get("steering")
        if steering is None or steering.dtype != "float32" or steering.shape != (1,):
            raise MetadataError("metadata outputs: no float32 [1] steering output")
        for state in self.state:
            if state.input not in inputs or state.output not in outputs:
                raise MetadataError(
                    f"metadata state {state.name}: no {state.input} input or {state.output} output"
                )
            if (outputs[state.output].shape, outputs[state.output].dtype) != (state.shape, "float32"):
                raise MetadataError(
                    f"metadata state {state.name}: output {state.output} is not float32{list(state.shape)}"
                )
        if len({state.input for state in self.state}) != len(self.state):
            raise MetadataError("metadata state: two states share an input")
        configured = self.model_config.get("architecture", self.architecture)
        if configured != self.architecture:
            raise MetadataError(
                f"metadata architecture {self.architecture!r} differs from its model_config's {configured!r}"
            )
        size = (self.model_config.get("input_height"), self.model_config.get("input_width"))
        if size != (None, None) and size != (frame.model_height, frame.model_width):
            raise MetadataError(
                f"metadata model_config input {size[0]}x{size[1]} differs from the frame spec's "
                f"{frame.model_height}x{frame.model_width}"
            )
        if self.checkpoint_sha256 and not re.fullmatch(r"[0-9a-f]{64}", self.checkpoint_sha256):
            raise MetadataError("metadata checkpoint_sha256: not a SHA-256 hex digest")


# What a model file may say. Steering: the car's physical lock is below 0.45 rad (F1TENTH:
# the servo's range [0.15, 0.85] is −0.26…0.31 rad), so a model's limits beyond 0.6 rad are no
# limit at all (docs/car.md).
MAX_STEERING_LIMIT_RAD = 0.6
NORMALIZATIONS = ("none", "minmax", "zscore", "both")
PRECISIONS = ("fp32", "int8")
DTYPES = ("uint8", "uint16", "float32")
MAX_OPSET = 64
MAX_SIDE = 8192  # pixels, and any tensor dimension
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./-]{0,127}")


class _Fields:
    """Typed access to one JSON object: a wrong type or value raises MetadataError naming the
    key (`where` prefixes it: "frame.raw_width")."""

    def __init__(self, data: dict, where: str = ""):
        self.data, self.where = data, where

    def fail(self, key: str, problem: str) -> MetadataError:
        return MetadataError(f"metadata {self.where}{key}: {problem}; re-export the model")

    def get(self, key: str, kinds, default=_MISSING):
        if key not in self.data:
            if default is _MISSING:
                raise self.fail(key, "missing")
            return default
        value = self.data[key]
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        if type(value) not in kinds:  # exact: a bool is not an int, a string is not a list
            names = " or ".join("null" if kind is type(None) else kind.__name__ for kind in kinds)
            raise self.fail(key, f"{value!r:.60} is not {names}")
        return value

    def integer(self, key: str, low: int, high: int, default=_MISSING) -> int:
        value = self.get(key, int, default)
        if not low <= value <= high:
            raise self.fail(key, f"{value} is out of range; allowed {low} … {high}")
        return value

    def number(self, key: str, low: float, high: float, default=_MISSING) -> float:
        value = self.get(key, (int, float), default)
        if not (math.isfinite(value) and low <= value <= high):
            raise self.fail(key, f"{value} is out of range; allowed {low} … {high}")
        return float(value)

    def choice(self, key: str, allowed: tuple[str, ...], default=_MISSING) -> str:
        value = self.get(key, str, default)
        if value not in allowed:
            raise self.fail(key, f"{value!r:.60} is not one of {', '.join(allowed)}")
        return value

    def name(self, key: str) -> str:
        value = self.get(key, str)
        if not _NAME.fullmatch(value):
            raise self.fail(key, f"{value!r:.60} is not a name (letters, digits, _ . / -)")
        return value

    def shape(self, key: str) -> tuple[int, ...]:
        value = self.get(key, list)
        if not 1 <= len(value) <= 4 or any(
            type(side) is not int or not 1 <= side <= 2 * MAX_SIDE for side in value
        ):
            raise self.fail(key, f"{value!r:.60} is not a shape (1 to 4 whole numbers ≥ 1)")
        return tuple(value)


def _object(item, where: str) -> _Fields:
    if type(item) is not dict:
        raise MetadataError(f"metadata {where}: {item!r:.60} is not an object; re-export the model")
    return _Fields(item, where + ".")


def _tensor(item, where: str) -> TensorSpec:
    fields = _object(item, where)
    return TensorSpec(
        fields.name("name"),
        fields.shape("shape"),
        fields.choice("dtype", DTYPES),
        fields.get("units", str, ""),
    )


def _state(item, where: str) -> StateSpec:
    fields = _object(item, where)
    return StateSpec(fields.name("name"), fields.name("input"), fields.name("output"), fields.shape("shape"))


def _frame(item) -> FrameSpec:
    fields, default = _object(item, "frame"), FrameSpec()
    unknown = sorted(set(item) - set(FrameSpec.__dataclass_fields__))
    if unknown:
        raise fields.fail(unknown[0], "unknown key")
    try:
        return FrameSpec(
            raw_width=fields.integer("raw_width", 1, MAX_SIDE, default.raw_width),
            raw_height=fields.integer("raw_height", 1, MAX_SIDE, default.raw_height),
            downscale=fields.integer("downscale", 1, 64, default.downscale),
            depth_units_m=fields.number("depth_units_m", 1e-6, 1.0, default.depth_units_m),
            depth_aligned_to_color=fields.get("depth_aligned_to_color", bool, default.depth_aligned_to_color),
            filter=fields.choice("filter", FILTERS, LEGACY_FILTER),  # files from before the area filter
            depth_align_at=fields.choice("depth_align_at", ALIGN_AT, default.depth_align_at),
        )
    except ValueError as error:
        raise MetadataError(f"metadata frame: {error}; re-export the model") from None


def _steering_limits(value: list) -> tuple[float, float]:
    if (
        len(value) != 2
        or any(type(limit) not in (int, float) or not math.isfinite(limit) for limit in value)
        or not -MAX_STEERING_LIMIT_RAD <= value[0] < 0 < value[1] <= MAX_STEERING_LIMIT_RAD
    ):
        raise MetadataError(
            f"metadata steering_limits_rad: {value!r:.60} is not [low, high] with "
            f"-{MAX_STEERING_LIMIT_RAD} ≤ low < 0 < high ≤ {MAX_STEERING_LIMIT_RAD} rad; re-export the model"
        )
    return float(value[0]), float(value[1])


def _intrinsics(item) -> Intrinsics:
    fields = _object(item, "intrinsics")
    try:
        return Intrinsics(
            width=fields.integer("width", 1, MAX_SIDE),
            height=fields.integer("height", 1, MAX_SIDE),
            **{key: fields.number(key, -1e6, 1e6) for key in ("fx", "fy", "cx", "cy")},
        )
    except ValueError as error:
        raise MetadataError(f"metadata {error}; re-export the model") from None


def load_session(path: str | Path, options=None):
    """An onnxruntime session of the ONNX file at `path` (CPU), with `options`; MetadataError
    names the file when it is missing or not a loadable model."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise MetadataError(f"{path}: no such model file")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own exception types
        message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise MetadataError(f"{path}: not a loadable ONNX model: {message}") from None


def read_metadata(source, name: str = "model") -> ModelMetadata:
    """Metadata of an ONNX file (path) or of an open onnxruntime InferenceSession (called
    `name` in messages)."""
    if isinstance(source, str | Path):
        session, name = load_session(source), str(source)
    else:
        session = source
    props = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in props:
        raise MetadataError(f"{name}: no '{METADATA_KEY}' metadata; was it made by edge-export?")
    try:
        return ModelMetadata.from_json(props[METADATA_KEY])
    except MetadataError as error:
        raise MetadataError(f"{name}: {error}") from None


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
