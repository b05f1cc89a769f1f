"""Shared fakes for runtime tests: a frame source and a scripted policy (the VESC end of a
pseudo-terminal is runtime.pty_vesc.PtyVesc)."""

from __future__ import annotations

import time

from edge.preprocess import FrameSpec
from edge.synthetic import synthetic_frames
from runtime.errors import SourceStalled
from runtime.frames import Frameset, SourceInfo


class FakeSource:
    """Synthetic framesets at `fps`; after `stall_after` frames it delivers nothing more
    (each read then waits its timeout and raises SourceStalled)."""

    def __init__(
        self,
        spec: FrameSpec,
        fps: float = 30.0,
        stall_after: int | None = None,
        skip_every: int = 0,
    ):
        self.spec, self.fps, self.stall_after, self.skip_every = spec, fps, stall_after, skip_every
        self.info = SourceInfo(
            "fake camera", spec.raw_width, spec.raw_height, fps, True, True, spec.depth_units_m
        )
        self._frames = list(synthetic_frames(spec, 4, seed=3))
        self.delivered = 0
        self.reopened = 0
        self._number = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def read(self, timeout_s: float) -> Frameset:
        if self.stall_after is not None and self.delivered >= self.stall_after:
            time.sleep(timeout_s)
            raise SourceStalled("fake camera stalled")
        time.sleep(1.0 / self.fps)
        self._number += 1
        if self.skip_every and self._number % self.skip_every == 0:
            self._number += 1  # a dropped frame: a gap in the frame numbers
        rgb, depth = self._frames[self.delivered % len(self._frames)]
        self.delivered += 1
        return Frameset(rgb, depth, self._number, self._number * 1000.0 / self.fps)

    def reopen(self) -> bool:
        self.reopened += 1
        return False


class ScriptedPolicy:
    """Returns scripted steering values (repeating the last); can raise or hang on a step."""

    throttle = 1.0

    def __init__(self, values, raise_at: int | None = None, hang_at: int | None = None, hang_s: float = 0.5):
        self.values, self.raise_at, self.hang_at, self.hang_s = (
            list(values),
            raise_at,
            hang_at,
            hang_s,
        )
        self.calls = 0
        self.resets = 0

    def step(self, frameset) -> float:
        index = self.calls
        self.calls += 1
        if index == self.raise_at:
            raise RuntimeError("injected policy failure")
        if index == self.hang_at:
            time.sleep(self.hang_s)
        return self.values[min(index, len(self.values) - 1)]

    def reset(self) -> None:
        self.resets += 1
