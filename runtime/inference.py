"""The exported model on the car: one onnxruntime session, the recurrent state in buffers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import onnxruntime as ort

from edge.camera import depth_to_color
from edge.metadata import MetadataError, ModelMetadata, check_graph, load_session, read_metadata
from edge.preprocess import ALIGN_REACH, depth_pixel_span, frame_feeds
from runtime.config import ModelSettings
from runtime.errors import ModelError, ModelMismatch
from runtime.frames import Frameset, SourceInfo


def session_options(threads: int, spinning: bool = False) -> ort.SessionOptions:
    """Options for a small graph on 2 cores, next to the camera's and the watchdog's threads.

    edge-run's default is 2 intra-op threads without spinning (`model.threads`,
    `model.spinning`): a thread that does not spin leaves its core to the camera driver and the
    watchdog between steps. What is fastest depends on the CPU: `edge-bench --tune` measures
    the choices on the car and writes the winner into its config. Full graph optimization,
    sequential execution.
    """
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return options


class OnnxPolicy:
    """`step(frameset) -> steering_rad` carrying the state; `reset()` zeroes it.

    Everything parseable is read once here; the per-frame path only fills the feed dict and
    copies the next state into preallocated buffers. The loop checks the steering angle.
    """

    throttle = 1.0  # the model steers; the speed comes from the config

    def __init__(
        self,
        path: str | Path,
        threads: int = ModelSettings.threads,
        options: ort.SessionOptions | None = None,
        spinning: bool = ModelSettings.spinning,
    ):
        path = Path(path)
        try:  # one session: its metadata is read and checked before anything else is opened
            self.session = load_session(path, options or session_options(threads, spinning))
            self.metadata: ModelMetadata = read_metadata(self.session, str(path))
        except MetadataError as error:
            raise ModelError(f"model: {error}") from None
        try:  # the graph must be what its metadata says, before anything is opened
            check_graph(self.metadata, self.session, f"model {path}")
        except MetadataError as error:
            raise ModelError(f"{error}; re-export the model") from None
        self.path = path
        meta = self.metadata
        self.steering_limits_rad = tuple(meta.steering_limits_rad)
        self._state = [np.zeros(spec.shape, np.float32) for spec in meta.state]
        self._outputs = ["steering"] + [spec.output for spec in meta.state]
        self._feeds: dict[str, np.ndarray] = {
            spec.input: buffer for spec, buffer in zip(meta.state, self._state, strict=True)
        }
        self.uses_depth = meta.uses_depth
        self.frame = meta.frame  # what the source must deliver
        self._inputs = {spec.name for spec in meta.inputs}  # older files take no depth_bytes
        self.name = meta.architecture

    def __enter__(self) -> OnnxPolicy:
        # The session is loaded at construction: its metadata decides what the source must
        # deliver before anything is opened. Nothing to open or close here.
        return self

    def __exit__(self, *exc) -> None:
        pass

    def check_source(self, info: SourceInfo) -> None:
        """Refuses a source that does not deliver what the model was trained on."""
        frame = self.metadata.frame
        model = f"model {self.path.name} ({self.metadata.architecture})"
        if (info.width, info.height) != (frame.raw_width, frame.raw_height):
            raise ModelMismatch(
                f"{model} takes {frame.raw_width}x{frame.raw_height} frames, but {info.name} delivers "
                f"{info.width}x{info.height}; set the camera to the model's resolution or re-export"
            )
        if self.uses_depth and not info.has_depth:
            raise ModelMismatch(f"{model} needs depth, but {info.name} has no depth stream")
        if self.uses_depth and frame.aligns_in_graph:
            self._feeds["depth_to_color"] = self._calibration(info, model)
        elif self.uses_depth and info.depth_aligned_to_color != frame.depth_aligned_to_color:
            wanted = "aligned to color" if frame.depth_aligned_to_color else "unaligned"
            given = "aligned to color" if info.depth_aligned_to_color else "unaligned"
            raise ModelMismatch(
                f"{model} was trained on {wanted} depth, but {info.name} delivers {given} depth"
            )
        if self.uses_depth and not math.isclose(info.depth_units_m, frame.depth_units_m, rel_tol=1e-3):
            raise ModelMismatch(
                f"{model} expects depth units of {frame.depth_units_m} m, but {info.name} "
                f"reports {info.depth_units_m} m"
            )

    def _calibration(self, info: SourceInfo, model: str) -> np.ndarray:
        """The map the graph aligns depth with, from the source's own calibration."""
        frame = self.metadata.frame
        if info.depth_aligned_to_color:
            raise ModelMismatch(
                f"{model} aligns depth to color itself, but {info.name} delivers depth already aligned; "
                "turn the camera's alignment off"
            )
        if info.intrinsics is None or info.depth_intrinsics is None or info.depth_to_color_m is None:
            raise ModelMismatch(
                f"{model} aligns depth to color itself and needs the camera's calibration "
                f"(color and depth intrinsics, depth-to-color extrinsics), which {info.name} does not give"
            )
        try:
            calibration = depth_to_color(
                info.depth_intrinsics, info.intrinsics, *info.depth_to_color_m, frame.depth_units_m,
                (frame.model_width, frame.model_height),
            )  # fmt: skip
        except ValueError as error:
            raise ModelMismatch(f"{info.name}: {error}") from None
        span = depth_pixel_span(calibration, frame.model_height, frame.model_width)
        if not span < ALIGN_REACH:
            raise ModelMismatch(
                f"{info.name}: a depth pixel spans {span:.2f} color pixels, more than the {ALIGN_REACH} "
                f"{model} aligns; give depth a resolution closer to color's"
            )
        return calibration

    def reset(self) -> None:
        for buffer in self._state:
            buffer.fill(0.0)

    def step(self, frameset: Frameset) -> float:
        feeds = self._feeds  # the state, and the camera's map where the graph aligns depth
        feeds.update(frame_feeds(frameset.rgb, frameset.depth if self.uses_depth else None, self._inputs))
        steering, *next_state = self.session.run(self._outputs, feeds)
        for buffer, update in zip(self._state, next_state, strict=True):
            np.copyto(buffer, update)
        return float(steering[0])
