"""A camera-less frame source for dry runs on the car and for tests: synthetic RGB-D frames
(edge.synthetic_frames), paced at the camera rate, with frame numbers and device-like timestamps."""

from __future__ import annotations

import math
import time

import numpy as np

from edge.camera import D435I_COLOR_BESIDE_DEPTH_M, D435I_DEPTH_NOMINAL, D435I_NOMINAL
from edge.preprocess import FrameSpec
from edge.synthetic_frames import synthetic_frames
from runtime.frames import Frameset, SourceInfo, host_now_ms

_DISTINCT_FRAMES = 16  # made once at start, then cycled: no generation cost per frame


def _nominal_calibration(spec: FrameSpec) -> dict:
    """A nominal D435i's calibration, for models whose graph aligns depth (edge.camera)."""
    return {
        "intrinsics": D435I_NOMINAL.scaled(spec.raw_width, spec.raw_height),
        "depth_intrinsics": D435I_DEPTH_NOMINAL.scaled(spec.raw_width, spec.raw_height),
        "depth_to_color_m": (tuple(np.eye(3).ravel()), D435I_COLOR_BESIDE_DEPTH_M),
    }


class SyntheticCamera:
    def __init__(self, spec: FrameSpec, fps: float = 30.0, paced: bool = True, clock=time.monotonic):
        self.spec, self.fps, self.paced, self.clock = spec, fps, paced, clock
        self.info = SourceInfo(
            name="synthetic camera",
            width=spec.raw_width,
            height=spec.raw_height,
            fps=fps,
            has_depth=True,
            depth_aligned_to_color=spec.depth_aligned_to_color and not spec.aligns_in_graph,
            depth_units_m=spec.depth_units_m,
            realtime=paced,
            **(_nominal_calibration(spec) if spec.aligns_in_graph else {}),
        )

    def __enter__(self) -> SyntheticCamera:
        self._frames = list(synthetic_frames(self.spec, _DISTINCT_FRAMES, seed=7))
        for rgb, depth in self._frames:
            rgb.flags.writeable = depth.flags.writeable = False
        self._count = 0
        self._start_s = self.clock()
        return self

    def __exit__(self, *exc) -> None:
        self._frames = []

    def read(self, timeout_s: float) -> Frameset:
        if self.paced:
            due_s = self._start_s + self._count / self.fps
            delay = due_s - self.clock()
            if delay > 0:
                time.sleep(delay)
        rgb, depth = self._frames[self._count % _DISTINCT_FRAMES]
        self._count += 1
        taken = host_now_ms() if self.paced else math.nan  # its "exposure": now
        return Frameset(rgb, depth, self._count, 1000.0 * (self._count - 1) / self.fps, taken)

    def reopen(self) -> bool:
        return True
