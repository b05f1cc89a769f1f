"""Mocked devices for benchmarks and tests: librealsense without a camera (a software_device
with color and depth sensors fed with synthetic frames, and recordings made from it with
librealsense's own recorder), and a VESC whose pseudo-terminal end is only drained."""

from __future__ import annotations

import os
import select
import threading
import time

import numpy as np
import pyrealsense2 as rs

from edge.preprocess import FrameSpec
from edge.synthetic_frames import synthetic_frames
from runtime.frames import host_now_ms

# The D435i's color camera sits about 15 mm beside the depth origin (the left imager).
COLOR_BASELINE_M = 0.015


class SoftwareCamera:
    """A librealsense software_device shaped like a D435i: depth (Z16) and color (RGB8), the
    color camera COLOR_BASELINE_M to the side, so that aligning depth to color has work to do
    (`rotation`, row-major [3, 3]: the color camera also turned by it; default none)."""

    def __init__(self, spec: FrameSpec, fps: int = 30, rotation=None, late_ms: float = 0.0):
        self.spec, self.fps, self.late_ms = spec, fps, late_ms
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, "software D435i")
        width, height = spec.raw_width, spec.raw_height
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height = width, height
        intrinsics.fx = intrinsics.fy = 0.72 * width
        intrinsics.ppx, intrinsics.ppy = (width - 1) / 2, (height - 1) / 2
        intrinsics.model, intrinsics.coeffs = rs.distortion.none, [0.0] * 5
        self.sensors, self.profiles = {}, {}
        for uid, (name, stream, fmt, bpp) in enumerate(
            (
                ("Stereo Module", rs.stream.depth, rs.format.z16, 2),
                ("RGB Camera", rs.stream.color, rs.format.rgb8, 3),
            )
        ):
            sensor = self.device.add_sensor(name)
            video = rs.video_stream()
            video.type, video.width, video.height, video.fps = stream, width, height, fps
            video.bpp, video.fmt, video.intrinsics, video.index, video.uid = (
                bpp,
                fmt,
                intrinsics,
                0,
                uid,
            )
            self.profiles[stream] = sensor.add_video_stream(video)
            self.sensors[stream] = sensor
        beside = rs.extrinsics()
        rotation = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
        beside.rotation = rotation.T.ravel().tolist()  # librealsense's is column-major
        beside.translation = [COLOR_BASELINE_M, 0.0, 0.0]
        self.profiles[rs.stream.depth].register_extrinsics_to(self.profiles[rs.stream.color], beside)
        self.sensors[rs.stream.depth].add_read_only_option(rs.option.depth_units, spec.depth_units_m)
        self.device.create_matcher(rs.matchers.default)
        self.frames = list(synthetic_frames(spec, 8, seed=11))
        self.sent = 0
        self._first_ms: float | None = None

    def send(self, index: int) -> None:
        """One frameset: frame number index + 1, stamped on a 1/fps clock in the host's time (as
        a D4xx's global time is) that starts at the first send, `late_ms` early: a camera whose
        frames reach the host late."""
        rgb, depth = self.frames[index % len(self.frames)]
        if self._first_ms is None:
            self._first_ms = host_now_ms() - index * 1000.0 / self.fps
        timestamp_ms = self._first_ms + index * 1000.0 / self.fps - self.late_ms
        for stream, pixels, bpp in ((rs.stream.depth, depth, 2), (rs.stream.color, rgb, 3)):
            frame = rs.software_video_frame()
            frame.pixels, frame.stride, frame.bpp = pixels, self.spec.raw_width * bpp, bpp
            frame.timestamp, frame.domain = timestamp_ms, rs.timestamp_domain.system_time
            frame.frame_number = index + 1
            frame.profile = self.profiles[stream].as_video_stream_profile()
            self.sensors[stream].on_video_frame(frame)
        self.sent += 1

    def stream(self, count: int | None = None, sent_at: dict | None = None) -> Feed:
        """Feeds framesets at the frame rate (on a fixed schedule, not drifting) from a thread
        until the returned feed is stopped (`set()`); `sent_at[frame_number]` gets each send
        time (time.perf_counter)."""

        def feed(halt: threading.Event) -> None:
            start = time.perf_counter()
            index = 0
            while not halt.is_set() and (count is None or index < count):
                delay = start + index / self.fps - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                if sent_at is not None:
                    sent_at[index + 1] = time.perf_counter()
                self.send(index)
                index += 1

        return Feed(feed)


class Feed:
    """A thread feeding a SoftwareCamera; `set()` stops it and waits for it to end. (Left
    running, a thread inside librealsense when Python exits aborts the process: "terminate
    called without an active exception", exit status 134.)"""

    def __init__(self, feed) -> None:
        self._halt = threading.Event()
        self._thread = threading.Thread(target=feed, args=(self._halt,), name="software-camera", daemon=True)
        self._thread.start()

    def set(self) -> None:
        self._halt.set()
        self._thread.join(timeout=5)


def record(path, spec: FrameSpec, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Writes `count` framesets to a recording with librealsense's recorder (.db3)."""
    camera = SoftwareCamera(spec)
    recorder = rs.recorder(str(path), camera.device)
    queue = rs.frame_queue(2 * count + 10)
    for stream in (rs.stream.depth, rs.stream.color):
        camera.sensors[stream].open(camera.profiles[stream])
        camera.sensors[stream].start(queue)
    time.sleep(0.1)  # let the recorder settle: the first frameset was lost now and then without
    for index in range(count):
        camera.send(index)
        time.sleep(0.005)
    time.sleep(0.2)
    for stream in (rs.stream.depth, rs.stream.color):
        camera.sensors[stream].stop()
        camera.sensors[stream].close()
    del recorder  # the file is complete once the recorder is gone
    return [camera.frames[i % len(camera.frames)] for i in range(count)]


class DrainedPort:
    """A pseudo-terminal for the VESC whose far end is read and discarded (bytes counted); it
    opens on entering the context and closes on leaving it."""

    def __init__(self):
        self.bytes = 0
        self._running = False

    def __enter__(self) -> DrainedPort:
        self.master, self._slave = os.openpty()
        self.port = os.ttyname(self._slave)
        self._running = True
        self._thread = threading.Thread(target=self._drain, name="vesc-drain", daemon=True)
        self._thread.start()
        return self

    def _drain(self) -> None:
        while self._running:
            if not select.select([self.master], [], [], 0.05)[0]:
                continue
            try:
                self.bytes += len(os.read(self.master, 65536))
            except OSError:
                time.sleep(0.01)

    def __exit__(self, *exc) -> None:
        self._running = False
        self._thread.join()  # before the descriptors close: a closed number is soon reused
        os.close(self._slave)
        os.close(self.master)
