"""RealSense frame sources through pyrealsense2: the live camera and recorded files.

The live source streams the color and depth sensors into a syncer that keeps one frameset
(the newest: stale ones are dropped, not queued). It works on any librealsense device, the
D435i or a `software_device` (how the tests drive it without a camera).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

from edge.camera import D435I_HEIGHT, D435I_WIDTH, Intrinsics
from runtime.errors import SourceEnded, SourceError, SourceStalled
from runtime.frames import Frameset, SourceInfo

RECORDING_SUFFIXES = (".bag", ".db3")


def _info(device, field) -> str:
    return device.get_info(field) if device.supports(field) else ""


def _depth_calibration(depth_profile, color_profile, aligned: bool) -> dict:
    """SourceInfo's depth_intrinsics and depth_to_color_m where depth is delivered unaligned."""
    if aligned:
        return {}
    extrinsics = depth_profile.get_extrinsics_to(color_profile)
    rotation = np.array(extrinsics.rotation).reshape(3, 3).T  # librealsense's is column-major
    return {
        "depth_intrinsics": _intrinsics(depth_profile),
        "depth_to_color_m": (tuple(rotation.ravel()), tuple(extrinsics.translation)),
    }


def _intrinsics(profile) -> Intrinsics:
    intr = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy)


# Timestamps on the host's clock (ms since the epoch): the D4xx's default global time maps the
# sensor's own clock (its exposure) onto it; the system time domain is the host's clock too.
HOST_DOMAINS = (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time)


def host_time_ms(frame) -> float:
    """When `frame` was taken on the host's clock (`runtime.frames.host_now_ms`): its own
    timestamp where the domain is the host's, else its arrival (librealsense's time of
    arrival metadata), else NaN."""
    if frame.get_frame_timestamp_domain() in HOST_DOMAINS:
        return frame.get_timestamp()
    if frame.supports_frame_metadata(rs.frame_metadata_value.time_of_arrival):
        return float(frame.get_frame_metadata(rs.frame_metadata_value.time_of_arrival))
    return math.nan


def _to_frameset(frames, align, realtime: bool = True) -> Frameset | None:
    """A complete frameset as numpy copies (librealsense recycles its buffers), or None."""
    frames = frames.as_frameset()
    if align is not None:
        frames = align.process(frames)
    color, depth = frames.get_color_frame(), frames.get_depth_frame()
    if not color or not depth:
        return None
    return Frameset.of(
        np.array(color.get_data(), dtype=np.uint8, copy=True),
        np.array(depth.get_data(), dtype=np.uint16, copy=True),
        color.get_frame_number(),
        color.get_timestamp(),
        host_time_ms(color) if realtime else math.nan,
    )


class RealSenseSource:
    """RGB8 + Z16 (by default the paper's 848×480) at `fps` from a RealSense camera (or a given
    librealsense device)."""

    def __init__(
        self,
        width: int = D435I_WIDTH,
        height: int = D435I_HEIGHT,
        fps: int = 30,
        align_depth_to_color: bool = True,
        serial: str = "",
        device=None,
    ):
        self.width, self.height, self.fps = width, height, fps
        self.align_depth = align_depth_to_color
        self.serial = serial
        self._given_device = device
        self._sensors: list = []
        self._syncer = None
        self._align = rs.align(rs.stream.color) if align_depth_to_color else None
        self.info: SourceInfo | None = None

    def __enter__(self) -> RealSenseSource:
        self._open()
        return self

    def __exit__(self, *exc) -> None:
        self._close()

    def _find_device(self):
        if self._given_device is not None:
            return self._given_device
        devices = list(rs.context().query_devices())
        if self.serial:
            devices = [d for d in devices if d.get_info(rs.camera_info.serial_number) == self.serial]
        if not devices:
            which = f"with serial {self.serial}" if self.serial else "at all"
            raise SourceError(
                f"no RealSense camera found {which}; check the USB 3 cable and the udev rules "
                "(runtime/deploy/99-edge-car.rules), or run with camera.source = 'synthetic'"
            )
        return devices[0]

    def _open(self) -> None:
        device = self._find_device()
        picks = {}
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                video = profile.as_video_stream_profile()
                wanted = (
                    (rs.stream.color, rs.format.rgb8)
                    if profile.stream_type() == rs.stream.color
                    else (rs.stream.depth, rs.format.z16)
                )
                if (
                    (profile.stream_type(), profile.format()) == wanted
                    and (video.width(), video.height(), profile.fps()) == (self.width, self.height, self.fps)
                    and profile.stream_type() not in picks
                ):
                    picks[profile.stream_type()] = (sensor, profile)
        missing = [
            name
            for stream, name in ((rs.stream.color, "RGB8"), (rs.stream.depth, "Z16"))
            if stream not in picks
        ]
        if missing:
            raise SourceError(
                f"the camera offers no {' or '.join(missing)} stream at {self.width}x{self.height} "
                f"{self.fps} fps; choose a resolution and rate it supports"
            )
        color_sensor, color_profile = picks[rs.stream.color]
        depth_sensor, depth_profile = picks[rs.stream.depth]
        # A constant frame rate: auto-exposure may not lower the fps in the dark.
        if color_sensor.supports(rs.option.auto_exposure_priority):
            color_sensor.set_option(rs.option.auto_exposure_priority, 0)
        depth_units_m = depth_sensor.as_depth_sensor().get_depth_scale()
        self._syncer = rs.syncer(1)
        self._sensors = []
        for sensor, profile in (picks[rs.stream.depth], picks[rs.stream.color]):
            sensor.open(profile)
            sensor.start(self._syncer)
            self._sensors.append(sensor)
        name = device.get_info(rs.camera_info.name) if device.supports(rs.camera_info.name) else "camera"
        serial = _info(device, rs.camera_info.serial_number)
        # From now on only this camera: another one plugged in after an unplug may sit
        # elsewhere on the car, with other intrinsics, and is not what the run was checked on.
        self.serial = self.serial or serial
        self.info = SourceInfo(
            name=f"RealSense {name}",
            width=self.width,
            height=self.height,
            fps=self.fps,
            has_depth=True,
            depth_aligned_to_color=self.align_depth,
            depth_units_m=depth_units_m,
            intrinsics=_intrinsics(color_profile),
            serial=serial,
            **_depth_calibration(depth_profile, color_profile, self.align_depth),
        )
        self._last_frame_number = -1

    def _close(self) -> None:
        for sensor in self._sensors:
            for action in (sensor.stop, sensor.close):
                try:
                    action()
                except RuntimeError:
                    pass  # already stopped or gone with the camera
        self._sensors = []

    def read(self, timeout_s: float) -> Frameset:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms <= 0:
                raise SourceStalled(f"no fresh frameset from the camera within {timeout_s * 1000:.0f} ms")
            try:
                ok, frames = self._syncer.try_wait_for_frames(remaining_ms)
                if not ok:
                    continue
                frameset = _to_frameset(frames, self._align)
            except RuntimeError as error:  # librealsense during an unplug, a failed align, …
                raise SourceStalled(f"camera error: {error}") from None
            if frameset is not None and frameset.frame_number != self._last_frame_number:
                self._last_frame_number = frameset.frame_number
                return frameset

    def reopen(self) -> bool:
        """After a stall: close, find the same camera (serial number) again and restart. False
        if it is not back."""
        self._close()
        try:
            self._open()
        except (SourceError, RuntimeError):
            return False
        return True


class RecordingSource:
    """A RealSense recording (.bag, or .db3 from librealsense ≥ 2.57) played frame by frame:
    non-real-time, so every frame is delivered (post-hoc inference on a recorded drive) but often
    the first one or two: librealsense's player starts in real time before set_real_time(False)
    takes hold (a seek back to the start instead delivers frames twice and out of order)."""

    def __init__(self, path: str | Path, align_depth_to_color: bool = True):
        self.path = Path(path)
        if self.path.suffix not in RECORDING_SUFFIXES:
            raise SourceError(f"{self.path}: a RealSense recording ends in .bag or .db3")
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such recording")
        self.align_depth = align_depth_to_color
        self._align = rs.align(rs.stream.color) if align_depth_to_color else None
        self.info: SourceInfo | None = None

    def __enter__(self) -> RecordingSource:
        self._pipeline = rs.pipeline()
        config = rs.config()
        config.enable_device_from_file(str(self.path), repeat_playback=False)
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as error:
            raise SourceError(f"{self.path}: librealsense cannot play it: {error}") from None
        playback = profile.get_device().as_playback()
        playback.set_real_time(False)
        streams = {stream.stream_type(): stream for stream in profile.get_streams()}
        if rs.stream.color not in streams:
            self._pipeline.stop()
            raise SourceError(f"{self.path}: the recording has no color stream")
        color = streams[rs.stream.color].as_video_stream_profile()
        has_depth = rs.stream.depth in streams
        depth_units_m = profile.get_device().first_depth_sensor().get_depth_scale() if has_depth else 0.001
        self.info = SourceInfo(
            name=f"recording {self.path.name}",
            width=color.width(),
            height=color.height(),
            fps=color.fps(),
            has_depth=has_depth,
            depth_aligned_to_color=self.align_depth,
            depth_units_m=depth_units_m,
            intrinsics=_intrinsics(color),
            realtime=False,
            **(_depth_calibration(streams[rs.stream.depth], color, self.align_depth) if has_depth else {}),
        )
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._pipeline.stop()
        except RuntimeError:
            pass

    def read(self, timeout_s: float) -> Frameset:
        # Playback is not real time: a frame that does not come within a second is the end.
        while True:
            ok, frames = self._pipeline.try_wait_for_frames(max(int(timeout_s * 1000), 1000))
            if not ok:
                raise SourceEnded("end of recording")
            frameset = _to_frameset(frames, self._align, realtime=False)
            if frameset is not None:
                return frameset

    def reopen(self) -> bool:
        return False
