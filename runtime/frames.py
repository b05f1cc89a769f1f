"""The one frame type, and the small interface every frame source offers."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from edge.camera import Intrinsics


@dataclass(frozen=True, slots=True)
class Frameset:
    """Color and depth taken together, with the device's frame number and timestamp.

    rgb: uint8 [H, W, 3]; depth: uint16 [H, W] in the camera's units (0 = no data) or None.
    `host_time_ms`: when the color frame was taken on the host's clock (`host_now_ms`): its
    exposure where the camera's clock is mapped to the host's (librealsense's global time), else
    when it arrived; NaN where not known (a recording). `label_rad`: the steering an expert
    gives for this very frame where one is there to ask (the simulator's, for DAgger), NaN on a
    car. The arrays are read-only: a frameset never changes after it was made.
    """

    rgb: np.ndarray
    depth: np.ndarray | None
    frame_number: int
    timestamp_ms: float
    host_time_ms: float = math.nan
    label_rad: float = math.nan

    @staticmethod
    def of(
        rgb: np.ndarray,
        depth: np.ndarray | None,
        frame_number: int,
        timestamp_ms: float,
        host_time_ms: float = math.nan,
        label_rad: float = math.nan,
    ) -> Frameset:
        rgb.flags.writeable = False
        if depth is not None:
            depth.flags.writeable = False
        return Frameset(
            rgb, depth, int(frame_number), float(timestamp_ms), float(host_time_ms), float(label_rad)
        )


def host_now_ms() -> float:
    """The host's clock as librealsense's global and system time domains give it (ms since the
    epoch): frame ages are this minus a frameset's `host_time_ms`."""
    return time.time() * 1e3


@dataclass(frozen=True)
class SourceInfo:
    """What a source delivers, compared with the model's metadata before the loop starts."""

    name: str
    width: int
    height: int
    fps: float
    has_depth: bool
    depth_aligned_to_color: bool
    depth_units_m: float
    intrinsics: Intrinsics | None = None  # the color camera's
    realtime: bool = True  # False for recordings played frame by frame
    serial: str = ""  # the camera's serial number, where it has one
    # Where depth is not aligned to color: the depth camera's intrinsics, and its extrinsics to
    # the color camera (rotation [3, 3], translation in metres [3]), for models that align it.
    depth_intrinsics: Intrinsics | None = None
    depth_to_color_m: tuple | None = None


class FrameSource(Protocol):
    """A context manager that yields framesets.

    `read(timeout_s)` blocks until the newest fresh frameset (never an older one than the last
    returned) and raises SourceStalled after `timeout_s` (or on any fault of the device, such
    as an unplug), SourceEnded at the end of a recording. `reopen()` tries to recover after a
    stall (a camera that came back); `info` then describes what came back.
    """

    info: SourceInfo

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc) -> None: ...

    def read(self, timeout_s: float) -> Frameset: ...

    def reopen(self) -> bool: ...


class Driver(Protocol):
    """Who steers: the exported model (`runtime.inference.OnnxPolicy`) or a person on the gamepad
    (`runtime.gamepad.HumanDriver`); the tests' scripted drivers and the benchmark's paper-style
    pipeline fit it too. A context manager; `check_source(info)` refuses a camera it cannot
    drive from (ModelMismatch) before anything moves; `step(frameset)` returns the steering in
    rad; `reset()` forgets the recurrent state (after a stall); `throttle` scales the configured
    speed; `uses_depth` says whether it reads depth (librealsense aligns it only then, or when
    recording); `steering_limits_rad` what it may ask for."""

    name: str
    uses_depth: bool
    throttle: float
    steering_limits_rad: tuple[float, float]

    def __enter__(self) -> Driver: ...

    def __exit__(self, *exc) -> None: ...

    def check_source(self, info: SourceInfo) -> None: ...

    def step(self, frameset: Frameset) -> float: ...

    def reset(self) -> None: ...
