"""Exports a checkpoint to ONNX and checks the file against torch before keeping it."""

from __future__ import annotations

import hashlib
import io
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

import edge
from edge.camera import D435I_NOMINAL, nominal_depth_to_color
from edge.errors import EdgeError
from edge.metadata import METADATA_KEY, MetadataError, ModelMetadata, StateSpec, TensorSpec, read_metadata
from edge.models import CheckpointError, build_model, load_checkpoint, save_checkpoint
from edge.models.config import ModelConfig, ModelConfigError
from edge.preprocess import DATASET_FILTER, FrameSpec, frame_feeds
from edge.preprocess_graph import DEPTH_SMALL, RGB_SMALL, Downscaler, build_preprocess_graph
from edge.steering import F1TENTH_STEERING_RAD
from edge.synthetic_frames import synthetic_frames
from export.graph import StepGraph

MIN_OPSET = 17
DEFORM_CONV_OPSET = 19  # DeformConv entered the standard ONNX domain in opset 19
TOLERANCE = 1e-4


class ExportError(EdgeError):
    """Export cannot go on; the message says what is wrong and what to do."""


@dataclass
class ParityReport:
    steps: int
    steering_max_abs_diff: float
    state_max_abs_diff: float

    @property
    def ok(self) -> bool:
        return self.steering_max_abs_diff <= TOLERANCE and self.state_max_abs_diff <= TOLERANCE

    def __str__(self) -> str:
        return (
            f"torch vs onnxruntime over {self.steps} steps: steering max abs diff "
            f"{self.steering_max_abs_diff:.2e} rad, "
            f"state max abs diff {self.state_max_abs_diff:.2e}"
        )


def export_checkpoint(
    checkpoint_path: str | Path,
    output_path: str | Path,
    opset: int = DEFORM_CONV_OPSET,
    parity_steps: int = 32,
) -> ParityReport:
    """Writes `output_path` only when the onnx checker and the parity check pass."""
    checkpoint_path, output_path = Path(checkpoint_path), Path(output_path)
    if not output_path.parent.is_dir():
        raise ExportError(
            f"{output_path}: the directory {output_path.parent} does not exist; create it or "
            "choose another -o"
        )
    checkpoint = load_checkpoint(checkpoint_path)
    model, config = checkpoint.model, checkpoint.model.config
    needs = DEFORM_CONV_OPSET if config.extractor in ("dcn", "zacn") else MIN_OPSET
    if opset < needs:
        reason = "DeformConv" if needs == DEFORM_CONV_OPSET else "this exporter"
        raise ExportError(f"opset {opset} is too low for {reason}: {config.architecture} needs ≥ {needs}")
    try:
        spec = checkpoint.frame_spec
    except CheckpointError as error:
        raise ExportError(str(error)) from None
    try:
        graph = StepGraph(model, spec).eval()
    except ValueError as error:
        raise ExportError(f"{checkpoint_path}: {error}") from None

    names = _io_names(model)
    proto = _trace(graph, spec, model, names, opset)
    metadata = _metadata(checkpoint, spec, names, opset, model)
    proto.metadata_props.add(key=METADATA_KEY, value=metadata.to_json())
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as error:
        raise ExportError(f"onnx checker rejected the graph: {str(error).splitlines()[0]}") from None

    serialized = proto.SerializeToString()
    report = check_parity(graph, serialized, metadata, spec, parity_steps)
    if not report.ok:
        raise ExportError(f"parity check failed (tolerance {TOLERANCE}): {report}; file not written")
    temporary = output_path.with_name(output_path.name + ".partial")
    temporary.write_bytes(serialized)
    temporary.replace(output_path)
    return report


def checkpoint_from_model(model_path: str | Path, checkpoint_path: str | Path) -> Path:
    """Writes a checkpoint rebuilt from an exported file: architecture and training facts from
    its metadata, weights from its initializers, which keep torch's parameter names. For
    re-exporting a model whose checkpoint is gone with a newer exporter (`edge-export
    OLD.onnx -o NEW.onnx`)."""
    model_path = Path(model_path)
    try:
        metadata = read_metadata(model_path)
        config = ModelConfig.from_dict(metadata.model_config)
    except (MetadataError, ModelConfigError) as error:
        raise ExportError(f"{model_path}: cannot rebuild its model: {error}") from None
    model = build_model(config)
    weights = {item.name: item for item in onnx.load(model_path).graph.initializer}
    state = {}
    for name, tensor in model.state_dict().items():
        stored = weights.get(f"model.{name}")
        array = None if stored is None else onnx.numpy_helper.to_array(stored)
        if array is None or array.shape != tuple(tensor.shape):
            raise ExportError(
                f"{model_path}: the file does not carry {name} {list(tensor.shape)} under its torch "
                "name (folded into other constants at export?); re-export from the checkpoint"
            )
        state[name] = torch.from_numpy(array.copy())
    model.load_state_dict(state, strict=True)
    facts = {
        **metadata.training,
        "frame_spec": metadata.frame.to_dict(),
        "steering_limits_rad": list(metadata.steering_limits_rad),
        "rebuilt_from": {"file": model_path.name, "checkpoint_sha256": metadata.checkpoint_sha256},
    }
    return save_checkpoint(checkpoint_path, model, facts)


def export_untrained(
    architecture: str, directory: Path, parity_steps: int = 32, spec: FrameSpec | None = None
) -> Path:
    """`directory/<architecture>.onnx` of a seeded, untrained model (cached, until another
    version of this package exports): for demos and latency figures, which do not depend on
    the weights. `spec`: the camera frames and filter (default: the D435i's 848×480, 4× down
    with new data's filter, DATASET_FILTER); another filter is named in the file name, and so is
    depth aligned at model resolution."""
    spec = spec or FrameSpec()
    name = architecture if spec.filter == DATASET_FILTER else f"{architecture}-{spec.filter}"
    name += "-align-in-model" if spec.aligns_in_graph else ""
    path = directory / f"{name}.onnx"
    if not path.exists() or (
        (metadata := read_metadata(path)).package_version != edge.__version__ or metadata.frame != spec
    ):
        directory.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(0)
        model = build_model(architecture, intrinsics=D435I_NOMINAL)
        checkpoint = save_checkpoint(directory / f"{name}.pt", model, facts={"frame_spec": spec.to_dict()})
        export_checkpoint(checkpoint, path, parity_steps=parity_steps)
    return path


def _io_names(model) -> dict:
    state = list(model.state_names)
    return {
        "state_in": [f"state_{name}" for name in state],
        "state_out": [f"next_state_{name}" for name in state],
        "state": state,
    }


def _trace(graph: StepGraph, spec: FrameSpec, model, names: dict, opset: int) -> onnx.ModelProto:
    """The torch step traced on frames at model resolution, behind the preprocessing graph."""
    height, width = spec.model_height, spec.model_width
    args = [torch.zeros(1, 3, height, width, dtype=torch.uint8)]
    frames = [RGB_SMALL]
    if model.config.uses_depth:
        # The TorchScript exporter has no uint16: trace with int32 and retype the input below.
        args.append(torch.zeros(1, height, width, dtype=torch.int32))
        frames.append(DEPTH_SMALL)
    args.extend(model.initial_state(1))
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            tuple(args),
            buffer,
            dynamo=False,
            opset_version=opset,
            input_names=frames + names["state_in"],
            output_names=["steering"] + names["state_out"],
            do_constant_folding=True,
        )
    step = onnx.load_from_string(buffer.getvalue())
    if model.config.uses_depth:
        _retype_depth_input(step)
    preprocess = build_preprocess_graph(spec, model.config.uses_depth, opset, planar=True)
    preprocess.ir_version = step.ir_version
    proto = onnx.compose.merge_models(preprocess, step, io_map=[(name, name) for name in frames])
    # merge_models keeps the default domain twice ("" set and unset), which onnxruntime's
    # quantization tools refuse: one entry per domain.
    opsets = {entry.domain: entry.version for entry in proto.opset_import}
    del proto.opset_import[:]
    proto.opset_import.extend(onnx.helper.make_opsetid(domain, version) for domain, version in opsets.items())
    proto.producer_name, proto.producer_version = "edge-export", edge.__version__
    return proto


def _retype_depth_input(proto: onnx.ModelProto) -> None:
    """Declares `depth_small` uint16, as the preprocessing makes it. Safe only because its
    consumers are Casts to float: check that rather than assume it."""
    consumers = [node for node in proto.graph.node if DEPTH_SMALL in node.input]
    if not consumers or any(node.op_type != "Cast" for node in consumers):
        raise ExportError("internal: depth_small is not consumed by Casts only; cannot retype it")
    for value in proto.graph.input:
        if value.name == DEPTH_SMALL:
            value.type.tensor_type.elem_type = onnx.TensorProto.UINT16


def _metadata(checkpoint, spec: FrameSpec, names: dict, opset: int, model) -> ModelMetadata:
    config = model.config
    facts = checkpoint.facts
    inputs = [TensorSpec("rgb", (1, spec.raw_height, spec.raw_width, 3), "uint8", "RGB8")]
    if config.uses_depth:
        units = f"depth units of {spec.depth_units_m} m, 0 = no data"
        inputs.append(TensorSpec("depth", (1, spec.raw_height, spec.raw_width), "uint16", units))
        shape = (1, spec.raw_height, 2 * spec.raw_width)
        inputs.append(TensorSpec("depth_bytes", shape, "uint8", "the depth frame's bytes, little-endian"))
        if spec.aligns_in_graph:
            units = "depth pixel → color pixel at model resolution, [K_c R K_d⁻¹ | K_c t / depth units]"
            inputs.append(TensorSpec("depth_to_color", (3, 4), "float32", units))
    state = [
        StateSpec(name, state_in, state_out, (1, size))
        for name, state_in, state_out, size in zip(
            names["state"], names["state_in"], names["state_out"], model.state_sizes, strict=True
        )
    ]
    inputs += [TensorSpec(item.input, item.shape, "float32") for item in state]
    outputs = [TensorSpec("steering", (1,), "float32", "rad")]
    outputs += [TensorSpec(item.output, item.shape, "float32") for item in state]
    # A checkpoint whose data did not say its car's steering range (an untrained model, or a
    # dataset built before recordings said it: training records it, edge.train.trainer) gets
    # the default car's; the car binds any model to its own range at start, and says so.
    limits = tuple(facts.get("steering_limits_rad", F1TENTH_STEERING_RAD))
    training = {
        key: value for key, value in facts.items() if key not in ("frame_spec", "steering_limits_rad")
    }
    return ModelMetadata(
        architecture=config.architecture,
        inputs=tuple(inputs),
        outputs=tuple(outputs),
        state=tuple(state),
        frame=spec,
        steering_limits_rad=limits,
        normalization=config.normalization,
        model_config=config.to_dict(),
        intrinsics=config.intrinsics,
        checkpoint_sha256=hashlib.sha256(checkpoint.path.read_bytes()).hexdigest(),
        package_version=edge.__version__,
        opset=opset,
        training=training,
    )


def check_parity(graph: StepGraph, serialized: bytes, metadata: ModelMetadata, spec: FrameSpec, steps: int):
    """Runs torch (on the preprocessing graph's frames) and onnxruntime (on the raw frames)
    side by side over `steps` different frames, each feeding its own state back, and reports
    the largest differences."""
    session = ort.InferenceSession(serialized, providers=["CPUExecutionProvider"])
    downscale = Downscaler(spec, metadata.uses_depth)
    calibration = nominal_depth_to_color(spec.model_width, spec.model_height, spec.depth_units_m)
    calibration = calibration if metadata.uses_depth and spec.aligns_in_graph else None
    torch_state = graph.model.initial_state(1)
    onnx_state = [state.numpy() for state in torch_state]
    steering_diff = state_diff = 0.0
    with torch.no_grad():
        for rgb, depth in synthetic_frames(spec, steps, seed=1):
            depth = depth if metadata.uses_depth else None
            rgb_small, depth_small = downscale(rgb, depth, calibration)
            args = [torch.from_numpy(np.ascontiguousarray(rgb_small.transpose(2, 0, 1)))[None]]
            if depth is not None:
                args.append(torch.from_numpy(depth_small.astype(np.int32))[None])
            steering, *torch_state = graph(*args, *torch_state)
            feeds = frame_feeds(rgb, depth, None, calibration)
            feeds.update({item.input: value for item, value in zip(metadata.state, onnx_state, strict=True)})
            onnx_steering, *onnx_state = session.run(None, feeds)
            steering_diff = max(steering_diff, float(np.abs(onnx_steering - steering.numpy()).max()))
            for ours, theirs in zip(onnx_state, torch_state, strict=True):
                state_diff = max(state_diff, float(np.abs(ours - theirs.numpy()).max()))
    return ParityReport(steps, steering_diff, state_diff)
