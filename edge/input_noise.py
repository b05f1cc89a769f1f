"""The paper's noise test, at the model's input: Gaussian noise of variance v in model units (RGB
in [0, 1], depth in metres), fresh every frame, on RGB, depth or both ("rgbd", the paper's
"RGB-D stream input"), clipped to the valid range or not. One definition, two uses:

- `perturbed_model(model, noise)`: a copy of an exported model that draws the noise inside the
  graph (ONNX RandomNormalLike) where the network receives its frames, after the downscale. The
  runtime contract (raw frames in) is untouched and the car's file is never changed: the
  simulator drives the copy (`sim.noise_variance`).
- `InputNoise.apply(frames)`: the same nodes on frames already in model units (the attention
  analysis, `edge.analysis.robustness`).

Variance v means σ = √v: 0.1 / 0.2 / 0.3 → σ 0.32 / 0.45 / 0.55, i.e. 81 / 114 / 140 levels of
255 for RGB and 32 / 45 / 55 cm for depth. Clipped: RGB to [0, 1], depth to [0, DEPTH_CLIP_M]
(what a D435 reports; 0 = no data). Clipping biases the mean of a channel towards the middle of
its range (a dark pixel can only get brighter), which unclipped noise does not; the study runs
both so that the two effects are told apart. Sensor noise on the raw camera pixels, before the
downscale averages most of it away, is a separate condition (`sim.camera_noise_variance`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from edge.errors import EdgeError
from edge.preprocess_graph import DEPTH_SMALL, RGB_SMALL

PAPER_VARIANCES = (0.1, 0.2, 0.3)
# Past the paper's, until a model fails (edge.analysis.noise_failure); the simulator's limit too.
MAX_VARIANCE = 16.0
CHANNELS = ("rgbd", "rgb", "depth")
DEPTH_CLIP_M = 10.0  # the D435's longest reported range; the simulated camera's too
PERTURBATION_KEY = "edge.input_noise"  # metadata of a perturbed copy: never a file for the car
OPSET = 19


class InputNoiseError(EdgeError, ValueError):
    """The noise cannot be applied as asked; the message says why and what to do."""


@dataclass(frozen=True)
class InputNoise:
    variance: float
    channels: str = "rgbd"
    clip: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if self.channels not in CHANNELS:
            raise InputNoiseError(
                f"noise channels: unknown {self.channels!r}; choose one of {', '.join(CHANNELS)}"
            )
        if not 0.0 <= self.variance <= MAX_VARIANCE:
            raise InputNoiseError(f"noise variance: {self.variance} is outside [0, {MAX_VARIANCE:g}]")

    @property
    def sigma(self) -> float:
        return float(np.sqrt(self.variance))

    def touches(self, channel: str) -> bool:
        return self.channels in ("rgbd", channel)

    def apply(self, frames: np.ndarray) -> np.ndarray:
        """Noisy copies of frames in model units, float32 [N, C, h, w] (C = 3: RGB; 4: RGB +
        depth in metres), run through the graph the closed loop uses, reseeded by `seed` on
        every call."""
        import onnxruntime as ort

        frames = np.ascontiguousarray(frames, dtype=np.float32)
        if frames.ndim != 4 or frames.shape[1] not in (3, 4):
            raise InputNoiseError(f"frames: expected [N, 3 or 4, h, w], got {list(frames.shape)}")
        session = ort.InferenceSession(
            self.frames_graph(frames.shape[1]).SerializeToString(), providers=["CPUExecutionProvider"]
        )
        return session.run(None, {"frames": frames})[0]

    def frames_graph(self, channels: int) -> onnx.ModelProto:
        """frames float [N, C, h, w] in model units → noisy frames: the analysis' graph."""
        nodes, initializers = [], []
        parts = [("rgb", "frames_rgb", 1.0)] + ([("depth", "frames_depth", 1.0)] if channels == 4 else [])
        _constant(initializers, "split", np.array([3] + ([1] if channels == 4 else []), np.int64))
        nodes.append(helper.make_node("Split", ["frames", "split"], [name for _, name, _ in parts], axis=1))
        noisy = [
            self._nodes(nodes, initializers, name, name + "_noisy", channel, scale)
            for channel, name, scale in parts
        ]
        nodes.append(helper.make_node("Concat", noisy, ["noisy"], axis=1))
        graph = helper.make_graph(
            nodes,
            "input_noise",
            [helper.make_tensor_value_info("frames", TensorProto.FLOAT, ["n", channels, "h", "w"])],
            [helper.make_tensor_value_info("noisy", TensorProto.FLOAT, ["n", channels, "h", "w"])],
            initializers,
        )
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])

    def _nodes(
        self, nodes: list, initializers: list, source: str, target: str, channel: str, scale: float
    ) -> str:
        """Appends `target` = `source` + noise (and clipping) for a tensor in units where the
        model's unit is `scale` of one (RGB as uint8 levels: 1/255; depth in camera units).
        Returns the name that carries the result (`source` itself when the channel is left
        clean)."""
        if not self.touches(channel) or self.variance == 0.0:
            return source
        # RGB and depth draw independently. Never seed 0: onnxruntime's engine (minstd_rand0)
        # takes 0 as 1, which would give RGB and depth the same draws.
        seed = float(self.seed * 2 + 1 + (channel == "depth"))
        drawn = f"{target}/noise"
        nodes.append(
            helper.make_node(
                "RandomNormalLike", [source], [drawn], mean=0.0, scale=self.sigma / scale, seed=seed
            )
        )
        if not self.clip:
            nodes.append(helper.make_node("Add", [source, drawn], [target]))
            return target
        nodes.append(helper.make_node("Add", [source, drawn], [f"{target}/unclipped"]))
        high = 1.0 if channel == "rgb" else DEPTH_CLIP_M
        _constant(initializers, f"{target}/low", np.float32(0.0))
        _constant(initializers, f"{target}/high", np.float32(high / scale))
        nodes.append(
            helper.make_node("Clip", [f"{target}/unclipped", f"{target}/low", f"{target}/high"], [target])
        )
        return target


def perturbed_model(model: str | Path, noise: InputNoise, expose: bool = False) -> onnx.ModelProto:
    """A copy of the exported model at `model` with `noise` drawn at the network's input, every
    step afresh. Its inputs, outputs and metadata are the model's (plus PERTURBATION_KEY).
    `expose` adds the noisy frames as outputs `noisy_rgb` / `noisy_depth` (float, in the
    units of rgb_small / depth_small), for tests."""
    from edge.metadata import MetadataError, read_metadata

    model = Path(model)
    try:
        metadata = read_metadata(model)
    except MetadataError as error:
        raise InputNoiseError(f"{model}: {error}") from None
    if noise.channels == "depth" and not metadata.uses_depth:
        raise InputNoiseError(f"{model}: noise on depth asked, but {metadata.architecture} sees no depth")
    proto = onnx.load(model)
    graph = proto.graph
    scales = {RGB_SMALL: ("rgb", 1.0 / 255.0), DEPTH_SMALL: ("depth", metadata.frame.depth_units_m)}
    for frame, (channel, scale) in scales.items():
        consumers = [index for index, node in enumerate(graph.node) if frame in node.input]
        if not consumers:
            if channel == "rgb":
                raise InputNoiseError(
                    f"{model}: no {frame} tensor in the graph (exported before edge-drive 0.2.0?); "
                    f"re-export it: edge-export {model} -o NEW.onnx"
                )
            continue
        if len(consumers) != 1 or graph.node[consumers[0]].op_type != "Cast":
            raise InputNoiseError(
                f"{model}: {frame} does not enter the network through one Cast; re-export it"
            )
        index = consumers[0]
        cast = graph.node[index]
        name = cast.output[0]  # what the network reads: the frame as float, now made noisy
        cast.output[0] = name + "/clean"
        nodes, initializers = [], []
        if noise._nodes(nodes, initializers, cast.output[0], name, channel, scale) != name:
            nodes = [helper.make_node("Identity", [cast.output[0]], [name])]  # this one stays clean
        for offset, node in enumerate(nodes, start=1):
            graph.node.insert(index + offset, node)
        graph.initializer.extend(initializers)
        if expose:
            graph.output.append(
                helper.make_tensor_value_info(
                    f"noisy_{channel}",
                    TensorProto.FLOAT,
                    ["n", "c", "h", "w"][: 4 if channel == "rgb" else 3],
                )
            )
            graph.node.append(helper.make_node("Identity", [name], [f"noisy_{channel}"]))
    proto.metadata_props.add(key=PERTURBATION_KEY, value=json.dumps(asdict(noise)))
    onnx.checker.check_model(proto)
    return proto


def _constant(initializers: list, name: str, value: np.ndarray) -> None:
    initializers.append(onnx.numpy_helper.from_array(np.asarray(value), name))
