"""A camera-less frame source for dry runs on the car and for tests: synthetic RGB-D frames
(edge.synthetic_frames), paced at the camera rate, with frame numbers and device-like timestamps."""

from __future__ import annotations

import time

from edge.preprocess import FrameSpec
from edge.synthetic_frames import synthetic_frames
from runtime.frames import Frameset, SourceInfo

_DISTINCT_FRAMES = 16  # made once at start, then cycled: no generation cost per frame


class SyntheticCamera:
    def __init__(self, spec: FrameSpec, fps: float = 30.0, paced: bool = True, clock=time.monotonic):
        self.spec, self.fps, self.paced, self.clock = spec, fps, paced, clock
        self.info = SourceInfo(
            name="synthetic camera",
            width=spec.raw_width,
            height=spec.raw_height,
            fps=fps,
            has_depth=True,
            depth_aligned_to_color=spec.depth_aligned_to_color,
            depth_units_m=spec.depth_units_m,
            realtime=paced,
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
        return Frameset(rgb, depth, self._count, 1000.0 * (self._count - 1) / self.fps)

    def reopen(self) -> bool:
        return True
