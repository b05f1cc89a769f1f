"""What the tests share: fakes (a frame source, a scripted policy), recorded episodes and test
images. The VESC's end of a pseudo-terminal is the product's own `runtime.pty_vesc.PtyVesc`,
the librealsense software camera the benchmark's `benchmarks.mock_devices`."""

from __future__ import annotations

import time

import numpy as np
from PIL import Image

from edge.preprocess import FrameSpec
from edge.synthetic_frames import synthetic_frames
from runtime.errors import SourceStalled
from runtime.frames import Frameset, SourceInfo
from runtime.record import EpisodeRecorder
from runtime.vesc import Command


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


def record_episode(root, frames: int, seed: int, steering_offset: float = 0.0, spec: FrameSpec | None = None):
    """An episode of `frames` synthetic framesets with steering 0.01 rad more each frame;
    returns (its directory, the (rgb, depth) pairs recorded)."""
    spec = spec or FrameSpec(raw_width=424, raw_height=240, downscale=2)
    info = SourceInfo("synthetic camera", spec.raw_width, spec.raw_height, 30.0, True, True, 0.001)
    pairs = list(synthetic_frames(spec, frames, seed=seed))
    with EpisodeRecorder(root, info, driver="expert", extra={"track": f"t{seed}"}) as recorder:
        for index, (rgb, depth) in enumerate(pairs):
            steering = steering_offset + 0.01 * index
            recorder.write(
                Frameset.of(rgb, depth, index + 1, index * 33.3), steering, Command(servo=0.5, duty=0.05)
            )
    return recorder.directory, pairs


def hard_edges_image(seed: int = 0) -> np.ndarray:
    """Saturated stripes and a checkerboard with noise: Lanczos ringing clips at 0 and 255."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:480, 0:848]
    image = np.stack(
        (
            (cols * 0.3 + 40 * np.sin(rows / 17.0)) % 256,
            (rows * 0.5 + (cols // 64) * 20) % 256,
            ((cols + rows) // 8 % 2) * 200 + 20,
        ),
        axis=-1,
    )
    return np.clip(image + rng.normal(0, 12, image.shape), 0, 255).astype(np.uint8)


def pillow_lanczos(rgb: np.ndarray, factor: int) -> np.ndarray:
    """Pillow's own Lanczos downscale: the outside reference for `edge.preprocess`."""
    height, width = rgb.shape[:2]
    return np.asarray(Image.fromarray(rgb).resize((width // factor, height // factor), Image.LANCZOS))
